"""Training configuration: one frozen TrainConfig, its validation, derived values and config.json round trip.

    config = TrainConfig(track="tiny", steps=50_000).validate()   # ValueError naming the field
    record = to_dict(config); config == from_dict(record)

TrainConfig holds the loop's settings (envs, steps, minibatch, discount, replay, exploration);
the nested AgentConfig holds the networks' and losses'. The named presets and `resolve` (a preset
with overrides) are in training.presets. Derived values (chunks, per-env buffer capacity) are
computed by functions here, never written back.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from typing import Optional

from mjx_racer.learn import sensor_dropout
from mjx_racer.sim import spec
from mjx_racer.sim.env_config import EnvConfig
from mjx_racer.learn.agents import AgentConfig

DISTILL_TEACHERS = ("last", "best")
"""TrainConfig.distill_teacher's values."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  """Everything a training run needs (static; recorded in RUN/config.json)."""

  track: str = "training"
  """Shipped track name or path to a track JSON file."""
  sensors: tuple = spec.SENSORS
  """Non-empty subset of physical, laser, camera (canonical order)."""
  max_steps: int = 1000
  """Training episode limit in control steps (EnvConfig.max_steps; truncation)."""
  random_start: bool = True
  """Training resets start at a uniformly random centerline point (EnvConfig.random_start)."""
  start_speed: float = 0.0
  """Initial forward speed of training episodes, m/s (EnvConfig.start_speed)."""
  start_speed_max: float = 0.0
  """When above start_speed, training resets draw their speed uniformly from
  [start_speed, start_speed_max] m/s (EnvConfig.start_speed_max); 0 = off."""
  reverse_prob: float = 0.0
  """Probability that a training reset drives the circuit backwards (EnvConfig.reverse_prob), so
  that a circuit of mostly left-hand corners also teaches right-hand ones; evaluations always
  drive the circuit's own direction. 0 = off."""
  start_history: bool = False
  """The frame stacks of a moving training reset show the car moving (EnvConfig.start_history):
  the frames of the last control steps along its start velocity; False = copies of the first
  frame, which at a random start speed look the same at every speed."""
  eval_max_steps: int = 2500
  """Control-step limit of the deterministic evaluation episode (fixed start, speed 0)."""
  eval_episodes: int = 1
  """Beyond the paper: deterministic episodes per evaluation, all at speed 0: the first from the
  track's start, the others from random centerline points (seeded, the same at every evaluation).
  The eval_* metrics are their means (eval_lap_time: over the episodes that lapped) and pick
  best.npz; 1 = the fixed-start episode alone."""
  stop_when_lapped: bool = False
  """Beyond the paper: stop the run (with a checkpoint, exit status 0) at the first evaluation in
  which every episode of every seed drove a full lap, so that its last checkpoint is a policy that
  laps; False = always train `steps` env steps."""
  stop_patience: int = 0
  """Beyond the paper: once every seed's best evaluation (best.npz) has driven a lap, stop the run
  (as stop_when_lapped does) at the first evaluation that leaves none of them younger than
  `stop_patience` evaluations: past its peak, training only costs time where the run keeps its
  best policy (distill_teacher="best"). 0 = off."""
  agent: AgentConfig = AgentConfig(algo="ddpg", dropout="sensor")
  """Network and loss hyper-parameters of the agent."""
  num_envs: int = 16
  """Environments stepped together (vmapped) per seed."""
  steps: int = 300_000
  """Total env steps per seed, summed over envs; rounded UP to whole chunks."""
  updates_per_step: int = 1
  """U: gradient updates after each vectorized step of all num_envs envs."""
  batch_size: int = 16
  """Minibatch size of the paper (used by the training loop)."""
  gamma: float = 0.99
  """Discount; the training loop passes it to replay.sample (batch.discount)."""
  n_step: int = 1
  """n of the n-step returns the replay buffer forms (1 = the paper's one-step targets)."""
  camera_free_updates: int = 0
  """Beyond the paper: C extra gradient updates after each vectorized step on minibatches without
  camera frames (camera_free_batch_size samples): they train the critic and the sub-policies that
  do not use the camera, with configurations drawn from P restricted to those. A camera update
  costs several times a camera-free one, so this is how the camera-less sub-policies get many
  samples per env step. Needs the camera, DDPG with Sensor Dropout and sd_objective 'sampled', and
  a camera-free agent.critic_sensors or agent.free_critic; 0 = off."""
  camera_free_batch_size: int = 128
  """Minibatch size of each camera-free update."""
  camera_shift: int = 0
  """Beyond the paper: each update moves every camera stack of its minibatch (s and s'
  independently) by a random integer shift of up to this many pixels, its border repeated (DrQ's
  augmentation, `mjx_racer.learn.augment`), so that many updates per transition do not overfit
  the camera encoder; the camera-free updates have no frames to shift. 0 = off."""
  distill_updates: int = 0
  """Beyond the paper: Adam steps at the end of training (when the run stops or its steps are
  done) that teach every Sensor Dropout sub-policy to act as the policy with every sensor does, on
  states from the replay ring (`mjx_racer.learn.distill`); the last checkpoint then holds the
  distilled policy. Needs Sensor Dropout over two sensors or more and the synchronous loop; 0 = off."""
  distill_batch_size: int = 128
  """Replay states per distillation step."""
  distill_lr: float = 3e-4
  """Adam's rate in the distillation steps."""
  distill_throttle_expectile: float = 0.5
  """Below 0.5, the distillation weights a student's accelerator error asymmetrically (an
  expectile, learn.distill.action_loss), so that a sub-policy that cannot see what makes the
  teacher brake learns a lower throttle than the mean of the teacher's; 0.5 = the squared error."""
  distill_config_teachers: tuple = ()
  """Beyond the paper: configurations with a teacher of their own, each "SUBSET=RUN" or
  "SUBSET=RUN:best": the distillation teaches that sub-policy the actions of RUN's policy (its last
  checkpoint, or its best evaluation), a run of the same number of seeds on sensors the
  configuration keeps, such as `physical=runs/physical`; seed k teaches seed k. So a sub-policy that
  cannot see what the all-sensor teacher sees learns from a policy that drives with what it sees.
  () = every configuration learns from the all-sensor policy."""
  distill_teacher_rings: bool = False
  """Beyond the paper, with distill_config_teachers: those configurations learn on states of the
  teacher run's own replay ring (RUN/checkpoint.npz), the states a policy of their sensors reaches,
  instead of this run's, which its policies reached with every sensor they had."""
  distill_ring_steps: int = 0
  """With distill_teacher_rings: after each distillation step, this many Adam steps on
  distill_batch_size states of each teacher's ring alone, read with the teacher's sensors only (no
  camera to encode, so they cost little beside the step), so that those configurations learn in
  more steps than the others; 0 = only their share of each step's batch."""
  distill_frozen: tuple = ()
  """Beyond the paper: sensors whose feature extractors the distillation leaves as they are, such
  as ("camera",): every sub-policy then learns in the layers after them, and no gradient runs back
  through those convolutions. () = the whole policy network learns."""
  distill_teacher: str = "last"
  """Which all-sensor policy the distillation teaches: "last" (the train state where training
  stopped) or "best" (each seed's best training evaluation, RUN/best.npz, which the last
  checkpoint then holds distilled). The training evaluations' starts are not the ones
  `mjx-racer eval` draws, so picking by them leaves those held out."""
  distill_rounds: int = 1
  """Rounds the distillation's distill_updates steps are split into, evenly. Before each round
  after the first, every env starts a fresh episode driven by the distilled sub-policies (one
  configuration per episode, drawn from P, at the end of the exploration noise) for
  distill_collect_steps vectorized steps, stored in the replay ring: the next round then teaches
  the states that the students reach, not only those of training (DAgger, Ross et al. 2011).
  Each round starts Adam afresh. 1 = one round on the training states."""
  distill_collect_steps: int = 1000
  """Vectorized steps of all envs that the students drive before each round after the first."""
  keep_best: bool = False
  """Beyond the paper: where no distillation runs, the last checkpoint holds each seed's best
  training evaluation (RUN/best.npz) instead of the train state where training stopped, so that a
  run whose evaluations peaked and fell ends with the policy of the peak. Needs evaluations and
  the synchronous loop."""
  buffer_capacity: int = 65_536
  """Replay transitions per seed, all envs together (per-env ring = capacity // num_envs)."""
  warmup_steps: int = 5_000
  """Env steps (summed over envs) of uniformly random actions before learning starts."""
  seeds: int = 1
  """K seeds trained together in one jit (vmap over seeds)."""
  seed: int = 0
  """S: seed k uses jax.random.fold_in(PRNGKey(S), k)."""
  chunk_steps: int = 100
  """Vectorized steps per jitted lax.scan chunk (Python runs only between chunks)."""
  asynchronous: bool = False
  """Beyond the paper: act and learn at the same time on two devices (training/asynchronous.py).
  The actor steps a chunk with the parameters the learner had at the chunk's start, while the
  learner makes the chunk's updates on the replay holding every earlier chunk; so the acting
  policy is one chunk (chunk_steps updates) older than in the synchronous loop. Needs 2 local
  devices (on a CPU, mjx-racer makes one per core) and one process."""
  log_every: int = 8_000
  """Env steps between metrics rows (rounded to chunk boundaries)."""
  eval_every: int = 40_000
  """Env steps between evaluation episodes (rounded to chunk boundaries; the last chunk always
  evaluates); 0 = never evaluate."""
  checkpoint_every: int = 100_000
  """Env steps between checkpoints (rounded to chunk boundaries); the end always checkpoints."""
  noise_start: float = 1.0
  """Exploration-noise scale at env step 0 (multiplies the OU process)."""
  noise_end: float = 0.1
  """Exploration-noise scale after noise_decay_steps."""
  noise_decay_steps: int = 200_000
  """Env steps (per seed, summed over envs) of the linear noise-scale decay."""
  ou_theta: float = 0.15
  """Mean reversion of the Ornstein-Uhlenbeck noise (Lillicrap et al.'s 0.15; the paper's supplementary B
  names OU noise without its parameters)."""
  ou_sigma: float = 0.2
  """Volatility of the Ornstein-Uhlenbeck noise (Lillicrap et al.'s 0.2)."""
  ou_mean_accel: float = 0.0
  """Long-run mean of the OU noise on the accelerator (0 = unbiased; > 0 pushes throttle)."""
  brake_prob: float = 0.0
  """Probability per env and step (after warm-up) that exploration replaces the accelerator by
  a uniform brake in [-1, 0]; 0 = off. Additive noise on a throttle saturated at +1 never brakes."""
  brake_anneal: bool = False
  """Beyond the paper: the brake probability decays with the exploration-noise scale, to
  brake_prob * noise_scale(t) / noise_start at env step t, so that late in the run the car drives
  at the speeds of its own (deterministic) policy; False = brake_prob throughout."""

  def _check_distill(self, usable: int) -> None:
    """The distillation's batch, rate and what it needs (Sensor Dropout, the synchronous loop)."""
    _check(
      _is_int(self.distill_batch_size) and 1 <= self.distill_batch_size <= usable,
      "distill_batch_size",
      f"an int in [1, {usable}] (the usable replay size)",
      self.distill_batch_size,
    )
    _check(math.isfinite(self.distill_lr) and self.distill_lr > 0, "distill_lr", "a finite number > 0", self.distill_lr)
    _check(
      0 < self.distill_throttle_expectile < 1,
      "distill_throttle_expectile",
      "in (0, 1)",
      self.distill_throttle_expectile,
    )
    _check(
      self.distill_teacher in DISTILL_TEACHERS, "distill_teacher", f"one of {DISTILL_TEACHERS}", self.distill_teacher
    )
    _check(
      self.distill_teacher == "last" or self.eval_every > 0,
      "distill_teacher",
      '"last" when eval_every is 0 (no evaluation picks a best policy)',
      self.distill_teacher,
    )
    for name in ("distill_rounds", "distill_collect_steps"):
      _check(_is_int(getattr(self, name)) and getattr(self, name) >= 1, name, "an int >= 1", getattr(self, name))
    _check(
      self.distill_updates % self.distill_rounds == 0,
      "distill_rounds",
      f"a divisor of distill_updates ({self.distill_updates}: each round takes an equal share)",
      self.distill_rounds,
    )
    _check(
      distill_applies(self),
      "distill_updates",
      "0 unless the run has Sensor Dropout over two sensors or more and is not asynchronous (it distils "
      f"into the sub-policies; dropout {self.agent.dropout!r}, {len(self.sensors)} sensor(s), "
      f"asynchronous {self.asynchronous})",
      self.distill_updates,
    )

  def _check_config_teachers(self) -> None:
    """distill_config_teachers: well-formed entries, one per configuration that drops a sensor,
    and a distillation to teach in."""
    _check(
      isinstance(self.distill_config_teachers, tuple)
      and (self.distill_updates > 0 or not self.distill_config_teachers),
      "distill_config_teachers",
      "a tuple of 'SUBSET=RUN[:last|best]', empty unless distill_updates > 0",
      self.distill_config_teachers,
    )
    subsets = []
    for text in self.distill_config_teachers:
      try:
        subsets.append(parse_config_teacher(text)[0])
      except ValueError as e:
        raise ValueError(f"distill_config_teachers: {e}") from None
      _check(
        set(subsets[-1]) < set(self.sensors),
        "distill_config_teachers",
        f"teachers of configurations that drop a sensor of {'+'.join(self.sensors)}",
        text,
      )
    _check(len(set(subsets)) == len(subsets), "distill_config_teachers", "one teacher per configuration", subsets)
    _check(
      isinstance(self.distill_ring_steps, int)
      and self.distill_ring_steps >= 0
      and (self.distill_teacher_rings or not self.distill_ring_steps),
      "distill_ring_steps",
      "an int >= 0, 0 unless distill_teacher_rings",
      self.distill_ring_steps,
    )
    _check(
      isinstance(self.distill_frozen, tuple) and set(self.distill_frozen) <= set(self.sensors) - {"physical"},
      "distill_frozen",
      f"a tuple of the sensors with a feature extractor of {'+'.join(self.sensors)}",
      self.distill_frozen,
    )
    _check(
      not self.distill_teacher_rings or bool(self.distill_config_teachers),
      "distill_teacher_rings",
      "False unless distill_config_teachers names a teacher (whose ring it reads)",
      self.distill_teacher_rings,
    )

  def _check_critic_sensors(self, sensors: tuple) -> None:
    """agent.critic_sensors within the sensors; camera_free_updates', agent.free_critic's and
    agent.split_trunk's requirements."""
    critic = self.agent.critic_sensors
    _check(
      not self.agent.free_critic or (self.camera_free_updates > 0 and "camera" in sensors and len(sensors) > 1),
      "free_critic",
      "False unless camera_free_updates > 0 and sensors hold the camera and another sensor",
      self.agent.free_critic,
    )
    _check(
      not self.agent.split_trunk or ("camera" in sensors and len(sensors) > 1),
      "split_trunk",
      "False unless sensors hold the camera and another sensor",
      self.agent.split_trunk,
    )
    if critic is not None:
      _check(set(critic) <= set(sensors), "critic_sensors", f"a subset of sensors {sensors}", critic)
    if not self.camera_free_updates:
      return
    agent = self.agent
    needs = (
      "camera" in sensors
      and agent.algo == "ddpg"
      and agent.dropout == "sensor"
      and ((critic is not None and "camera" not in critic) or agent.free_critic)
      and agent.sd_objective == "sampled"
    )
    _check(
      needs,
      "camera_free_updates",
      "0 unless sensors include camera, with algo ddpg, dropout sensor, critic_sensors without camera "
      "or free_critic, sd_objective sampled",
      self.camera_free_updates,
    )
    free = [s != "camera" for s in sensors]
    try:
      sensor_dropout.restrict_probs(sensor_dropout.config_probs(len(sensors), agent.dropout_probs), free)
    except ValueError as e:
      raise ValueError(f"camera_free_updates: {e}") from None

  def validate(self) -> "TrainConfig":
    """Raises ValueError naming the bad field and what is allowed; returns self."""
    _check(isinstance(self.track, str) and self.track, "track", "a shipped track name or a JSON path", self.track)
    try:
      sensors = spec.check_sensors(self.sensors)
    except ValueError as e:
      raise ValueError(f"sensors: {e}") from None
    for name in (
      "max_steps",
      "eval_max_steps",
      "eval_episodes",
      "num_envs",
      "steps",
      "updates_per_step",
      "batch_size",
      "buffer_capacity",
      "seeds",
      "chunk_steps",
      "log_every",
      "noise_decay_steps",
    ):
      value = getattr(self, name)
      _check(_is_int(value) and value >= 1, name, "an int >= 1", value)
    for name in ("warmup_steps", "eval_every", "checkpoint_every", "seed", "camera_free_updates", "distill_updates"):
      value = getattr(self, name)
      _check(_is_int(value) and value >= 0, name, "an int >= 0", value)
    _check(0 <= self.gamma <= 1, "gamma", "in [0, 1]", self.gamma)
    _check(_is_int(self.n_step) and 1 <= self.n_step <= 100, "n_step", "an int in [1, 100]", self.n_step)
    _check(isinstance(self.agent, AgentConfig), "agent", "an AgentConfig", type(self.agent).__name__)
    try:
      self.agent.validate(len(sensors))
    except ValueError as e:
      raise ValueError(f"agent.{e}") from None
    self._check_critic_sensors(sensors)
    per_env = self.buffer_capacity // self.num_envs
    _check(per_env >= 5, "buffer_capacity", f"at least 5 * num_envs = {5 * self.num_envs}", self.buffer_capacity)
    usable = (per_env - 4) * self.num_envs
    _check(
      self.batch_size <= usable,
      "batch_size",
      f"<= the usable replay size {usable} (buffer_capacity {self.buffer_capacity}, num_envs {self.num_envs})",
      self.batch_size,
    )
    if self.camera_free_updates:
      _check(
        _is_int(self.camera_free_batch_size) and 1 <= self.camera_free_batch_size <= usable,
        "camera_free_batch_size",
        f"an int in [1, {usable}] (the usable replay size)",
        self.camera_free_batch_size,
      )
    if self.distill_updates:
      self._check_distill(usable)
    self._check_config_teachers()
    _check(
      not self.keep_best or (self.eval_every > 0 and not self.asynchronous),
      "keep_best",
      "False without evaluations (eval_every 0) or in an asynchronous run",
      self.keep_best,
    )
    _check(
      _is_int(self.camera_shift) and 0 <= self.camera_shift <= 16,
      "camera_shift",
      "an int in [0, 16]",
      self.camera_shift,
    )
    _check(
      not self.camera_shift or "camera" in sensors,
      "camera_shift",
      "0 without the camera sensor",
      self.camera_shift,
    )
    _check(
      self.warmup_steps < self.steps, "warmup_steps", f"< steps ({self.steps}) or nothing is learned", self.warmup_steps
    )
    for name in ("noise_start", "noise_end", "ou_sigma"):
      _check(
        math.isfinite(getattr(self, name)) and getattr(self, name) >= 0,
        name,
        "a finite number >= 0",
        getattr(self, name),
      )
    _check(0 <= self.ou_theta <= 1, "ou_theta", "in [0, 1]", self.ou_theta)
    _check(-1 <= self.ou_mean_accel <= 1, "ou_mean_accel", "in [-1, 1]", self.ou_mean_accel)
    _check(0 <= self.brake_prob <= 1, "brake_prob", "in [0, 1]", self.brake_prob)
    _check(isinstance(self.brake_anneal, bool), "brake_anneal", "True or False", self.brake_anneal)
    _check(
      not self.brake_anneal or self.noise_start > 0,
      "brake_anneal",
      "False when noise_start is 0 (it scales brake_prob by noise_scale / noise_start)",
      self.brake_anneal,
    )
    _check(isinstance(self.asynchronous, bool), "asynchronous", "True or False", self.asynchronous)
    _check(isinstance(self.stop_when_lapped, bool), "stop_when_lapped", "True or False", self.stop_when_lapped)
    _check(
      _is_int(self.stop_patience) and self.stop_patience >= 0 and (self.stop_patience == 0 or self.eval_every > 0),
      "stop_patience",
      "an int >= 0, and 0 when eval_every is 0 (it counts evaluations)",
      self.stop_patience,
    )
    _check(
      not self.stop_when_lapped or self.eval_every > 0,
      "stop_when_lapped",
      "False when eval_every is 0 (it stops at an evaluation)",
      self.stop_when_lapped,
    )
    try:
      EnvConfig(**env_options(self)).validate()
    except ValueError as e:
      raise ValueError(f"env option {e}") from None
    return self


def parse_config_teacher(text) -> tuple:
  """'SUBSET=RUN[:last|best]' (TrainConfig.distill_config_teachers) -> (sensors in canonical
  order, RUN, "last" or "best"); ValueError for another form or an unknown sensor."""
  if not isinstance(text, str):
    raise ValueError(f"a configuration teacher is a string SUBSET=RUN[:last|best], got {text!r}")
  subset, sep, source = text.partition("=")
  run, which = source.rsplit(":", 1) if source.endswith((":last", ":best")) else (source, "last")
  if not sep or not subset or not run:
    raise ValueError(f"a configuration teacher is SUBSET=RUN[:last|best], e.g. physical=runs/physical, got {text!r}")
  try:
    return spec.canonical_sensors(subset.split("+")), run, which
  except spec.EnvConfigError as e:
    raise ValueError(f"configuration teacher {text!r}: {e}") from None


def distill_applies(config: TrainConfig) -> bool:
  """Whether a config has sub-policies to distil into: Sensor Dropout over two sensors or more, in
  the synchronous loop (TrainConfig.distill_updates needs it; presets.resolve turns a preset's
  distillation off where it does not hold)."""
  return config.agent.dropout == "sensor" and len(config.sensors) > 1 and not config.asynchronous


def _is_int(x) -> bool:
  return isinstance(x, int) and not isinstance(x, bool)


def _check(ok, field: str, allowed: str, got) -> None:
  if not ok:
    raise ValueError(f"{field} must be {allowed}, got {got!r}")


# --- derived values (computed, never stored) --------------------------------------
def env_options(config: TrainConfig) -> dict:
  """EnvConfig fields of the training env."""
  return dict(
    max_steps=config.max_steps,
    random_start=config.random_start,
    start_speed=config.start_speed,
    start_speed_max=config.start_speed_max,
    start_history=config.start_history,
    reverse_prob=config.reverse_prob,
  )


STANDING_START = dict(start_speed=0.0, start_speed_max=0.0, reverse_prob=0.0)
"""EnvConfig fields of an evaluation episode's start: speed 0, the circuit's own direction."""


def eval_env_options(config: TrainConfig, random_start: bool = False, max_steps: Optional[int] = None) -> dict:
  """EnvConfig fields of an evaluation env: a standing start (speed 0, whatever start speeds the
  training drew), at points[0] or, with random_start, at a seeded random centerline point;
  max_steps defaults to the run's eval_max_steps. They override the training env's options."""
  return dict(
    max_steps=config.eval_max_steps if max_steps is None else max_steps,
    random_start=random_start,
    **STANDING_START,
  )


def chunk_env_steps(config: TrainConfig) -> int:
  """Env steps per chunk, summed over envs."""
  return config.chunk_steps * config.num_envs


def num_chunks(config: TrainConfig) -> int:
  """Chunks the run takes: steps rounded up to whole chunks."""
  return -(-config.steps // chunk_env_steps(config))


def per_env_capacity(config: TrainConfig) -> int:
  """Ring-buffer length of each env."""
  return config.buffer_capacity // config.num_envs


HISTORY_EVERY = 128
"""With start_history, the replay keeps the start history of one episode per this many stored steps
of each env (episodes are longer than that on average; a shorter one's stacks repeat the first frame)."""


def history_slots(config: TrainConfig) -> int:
  """Episodes per env whose start histories the replay keeps: 0 without start_history, moving starts or
  stacked sensors (the stacks of a standing start are copies of its first frame)."""
  stacked = any(s in spec.STACKED_SENSORS for s in config.sensors)
  moving = max(config.start_speed, config.start_speed_max) > 0
  if not (config.start_history and moving and stacked):
    return 0
  return max(1, per_env_capacity(config) // HISTORY_EVERY)


def crossed(interval: int, before: int, after: int) -> bool:
  """True when a multiple of `interval` lies in (before, after]; interval 0 = never."""
  return interval > 0 and after // interval > before // interval


AGENT_FIELDS = frozenset(f.name for f in dataclasses.fields(AgentConfig))
TRAIN_FIELDS = frozenset(f.name for f in dataclasses.fields(TrainConfig))
"""The field names of the two config dataclasses (training.presets.resolve takes both as overrides)."""


# --- JSON round trip ---------------------------------------------------------------
_OMITTED_AT_DEFAULT = (
  "brake_anneal",
  "eval_episodes",
  "stop_when_lapped",
  "stop_patience",
  "start_history",
  "reverse_prob",
  "agent.lr_decay_updates",
  "agent.simultaneous_updates",
  "agent.fusion",
  "agent.sd_objective",
  "agent.critic_sensors",
  "agent.free_critic",
  "agent.split_trunk",
  "agent.mask_input",
  "agent.config_critic",
  "agent.shared_encoder",
  "camera_free_updates",
  "camera_free_batch_size",
  "camera_shift",
  "distill_updates",
  "distill_batch_size",
  "distill_lr",
  "distill_throttle_expectile",
  "distill_teacher",
  "distill_config_teachers",
  "distill_teacher_rings",
  "distill_ring_steps",
  "distill_frozen",
  "distill_rounds",
  "distill_collect_steps",
  "keep_best",
)
"""Fields added after runs were recorded ("agent.x": AgentConfig's x): to_dict leaves them out while
they hold their default, so the config.json, the configuration hash (resume) and the experiments'
cached runs of earlier runs stay valid (from_dict fills the default back in)."""

RECORDED_IN_AGENT = ("batch_size", "gamma", "n_step")
"""TrainConfig fields that config.json records inside "agent", as every earlier record holds them:
to_dict writes them there and from_dict reads them from there, so that the config.json, the
configuration hash (resume, best.npz) and the experiments' cached runs of earlier runs stay valid."""


def to_dict(config: TrainConfig) -> dict:
  """Plain JSON-able dict (agent nested, with the RECORDED_IN_AGENT fields; tuples as lists); `track`
  is the track reference string."""
  data = json.loads(json.dumps(dataclasses.asdict(config)))
  for path in _OMITTED_AT_DEFAULT:
    *parent, name = path.split(".")
    obj, record = (config.agent, data["agent"]) if parent else (config, data)
    if getattr(obj, name) == getattr(type(obj), name):
      del record[name]
  data["agent"].update({name: data.pop(name) for name in RECORDED_IN_AGENT})
  return data


def run_record(config: TrainConfig, track_json: dict, preset: str) -> dict:
  """What RUN/config.json holds: the resolved config with `track` = the track's JSON dict
  (name, width, points), the original reference in `track_source`, and the preset name."""
  record = to_dict(config)
  record.update(track=track_json, track_source=config.track, preset=preset)
  return record


def from_record(record: dict) -> tuple:
  """Inverse of run_record: (TrainConfig, track JSON dict)."""
  data = dict(record)
  track_json = data.pop("track")
  if not isinstance(track_json, dict):
    raise ValueError("config.json: key 'track' must hold the track's JSON dict (name, width, points)")
  data["track"] = data.pop("track_source", track_json.get("name", "track"))
  return from_dict(data), track_json


def from_dict(data: dict) -> TrainConfig:
  """Inverse of to_dict (extra keys such as `preset` are ignored)."""
  agent = dict(data["agent"])
  agent.setdefault("critic_dropout", True)  # runs recorded before the field existed dropped it too
  if agent.get("dropout_probs") is not None:
    agent["dropout_probs"] = tuple(agent["dropout_probs"])
  if agent.get("critic_sensors") is not None:
    agent["critic_sensors"] = tuple(agent["critic_sensors"])
  fields = {k: v for k, v in data.items() if k in TRAIN_FIELDS and k != "agent"}
  fields.update({name: agent.pop(name) for name in RECORDED_IN_AGENT if name in agent})
  fields["sensors"] = tuple(fields["sensors"])
  for name in ("distill_config_teachers", "distill_frozen"):
    if name in fields:
      fields[name] = tuple(fields[name])
  unknown = sorted(set(agent) - AGENT_FIELDS)
  if unknown:
    raise ValueError(f"config.json: unknown agent field {unknown[0]!r}")
  return TrainConfig(agent=AgentConfig(**agent), **fields).validate()


def config_hash(config: TrainConfig, track_json: dict) -> str:
  """Short stable hash of the configuration (all but `steps`, which a resume may extend) and the track."""
  text = json.dumps([dict(to_dict(config), steps=None), track_json], sort_keys=True)
  return hashlib.sha256(text.encode()).hexdigest()[:16]


def dropout_probs(config: TrainConfig):
  """(N,) acting/training configuration probabilities (uniform when dropout_probs is None)."""
  return sensor_dropout.config_probs(len(config.sensors), config.agent.dropout_probs)
