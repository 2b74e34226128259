"""The learners in pure JAX: networks, Sensor Dropout, replay, Adam, exploration noise, DDPG and NAF."""
