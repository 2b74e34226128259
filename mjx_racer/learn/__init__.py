"""The learners: multimodal networks, Sensor Dropout, the replay buffer, Adam, exploration noise
and the DDPG / NAF agents (pure JAX)."""
