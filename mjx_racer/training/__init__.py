"""Training runs: configuration and presets, the jitted training chunk, the host loop, run folders.

Outline (K seeds are vmapped; one seed shown; D devices on a 1-D mesh, axis "dev"):

  carry = init_carry(key)                        # carry: agent, replay, N env states, OU, masks, keys
  for chunk in range(num_chunks):                # loop: Python logs, evaluates, checkpoints only
    carry, summary = train_chunk(carry, chunk)   # step: jit, lax.scan of chunk_steps train_step's
    evaluate(train_state)                        # evaluator: deterministic episode(s), all sensors on

Modules, in the order the data flows:
  config        TrainConfig, its presets and validation, the config.json round trip
  acting        the randomness of one vectorized step (OU noise, brakes, resets, masks), the exploring action
  carry         the Carry of one seed and its initial value
  step          the jitted train step and chunk (act, store, sample, update)
  sharding      the device mesh, where each Carry leaf lies on it, the vmap over seeds
  asynchronous  the actor and the learner on two devices (config.asynchronous)
  evaluator     deterministic evaluation episodes during training
  trainer       the jitted init / chunk / evaluate of a config, a track and a mesh
  checkpoint    the .npz checkpoint format, atomic writes
  run_folder    RUN/config.json, checkpoint.npz and best.npz, and whether they fit a run
  logger        RUN/metrics.csv, TensorBoard events and the progress line
  distributed   jax.distributed set-up and the other processes' part
  loop          the host loop between chunks (`run`)
"""
