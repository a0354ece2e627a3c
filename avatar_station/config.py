"""The avatar station's settings: one TOML file, validated at start-up, every field with a safe default.

::

    site = "avatar"
    store = "avatar.sqlite"            # the job store (SQLite, WAL)
    expected_delay = 1.3               # one-way delay to the operator site, seconds (timeouts derive from it)

    [zenoh]                            # this site's Zenoh domain (common.zenoh_config.ZenohSettings)
    listen = ["tcp/127.0.0.1:7471"]

    [http]
    host = "127.0.0.1"                 # loopback by default; another address needs a token
    port = 8470
    token = ""                         # bearer token for state-changing endpoints ("": generated per run)

    [farm]                             # the robot farm (avatar_station.farm.config.FarmConfig)
    workers = 2                        # simulation workers (process backend: 0 simulates in this process)
    backend = "process"                # "process" (workers on this host) | "ray" (Ray actors; .[ray] extra)
    # ray_address = "auto"             # backend "ray" only: "local" (the default), "auto" or "host:port"
    # chunk_timeout = 600.0            # also seed, nthread, target_only, start_timeout, max_attempts

    [robot]                            # the robot driver, its own process (avatar_station.robot_driver)
    attach = false                     # false: start mmt-robot as a child (restarted if it exits);
                                       # true: attach to a driver already running (a hardware driver)
    # zenoh = {...}                    # the avatar's session for the robot's keys (default: child: a
                                       # socket in the state folder; attach: listen on tcp/127.0.0.1:7472)
    timeout = 5.0                      # seconds for a reply (execute: execute_timeout = 300.0)
    retry = 0.5                        # seconds between looks while the robot is unreachable

    [robot.world]                      # the child's simulated world (its own config; scene: also what
    scene = "floating"                 # the farm simulates, checked against the driver's state)
    shift = [0.0, 0.0]                 # each job's object moves this far (m) from its resting pose
    perception_error = 0.0             # the robot perceives the object this far off (m) ...
    perception_seed = 0                # ... in a horizontal direction drawn from this seed
    uncertainty = 0.03                 # the perception uncertainty the robot states (m)

    [pipeline]
    max_attempts = 3                   # deployments per job (a failed one re-plans with what it taught)
    replan_mode = "belief"             # after a failed deployment: "belief" | "reperceive" | "robot"
    belief_particles = 128             # pose hypotheses in the avatar's belief about the object
    check_success = 0.25               # robust success: the plan grasps in this share of belief draws

Re-plan modes (``avatar_station.replan``): ``belief`` explains the failed attempt's sensor record on the
farm against every hypothesis, fuses a new perception and learns against the updated belief;
``reperceive`` starts a new belief from a new perception only; ``robot`` learns with every roll-out
executed on the robot itself, one at a time, inside the safety envelope (slow by design). The avatar
never learns against the object's true pose: the paper's evaluation mode (``oracle``) exists only in
``mmt-experiment belief``, and no config can select it. ``replan_world``, the setting that used to make
re-planning learn against the true pose, is refused with a message saying what replaced it.

A bad value stops start-up with a message naming the field (``common.settings``). The ``[world]`` table,
the simulated world's name before the robot became its own process, is still read as ``[robot.world]``
(giving both is refused); :attr:`AvatarConfig.world` is ``robot.world``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Final, Literal

from pydantic import AliasChoices, BaseModel, ConfigDict, Field, model_validator

from avatar_station.farm.config import FarmConfig
from common.service import HttpSettings
from common.vocabulary import DEFAULT_SCENE, SceneName
from common.workspace import TABLE_HALF
from common.zenoh_config import AVATAR_ENDPOINT, ZenohSettings

ROBOT_ENDPOINT: Final = "tcp/127.0.0.1:7472"
"""Where an attached robot driver meets the avatar by default (the avatar's robot session listens here)."""


def _default_zenoh() -> ZenohSettings:
    return ZenohSettings(listen=[AVATAR_ENDPOINT])


class AvatarHttp(HttpSettings):
    port: Annotated[int, Field(ge=0, le=65535)] = 8470


FarmSettings = FarmConfig
"""The ``[farm]`` table is the farm's own :class:`~avatar_station.farm.config.FarmConfig` (workers,
backend, ray_address, seed, timeouts, …; one model, one set of rules); ``farm.scene`` follows
``world.scene``. Kept under this name for the settings' callers."""


class WorldSettings(BaseModel):
    """The simulated remote world behind the robot interface."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    scene: SceneName = DEFAULT_SCENE
    shift: tuple[float, float] = (0.0, 0.0)
    """Metres the job's object moves (x, y) from its resting pose when the job arrives ("during the
    delay"); it goes back to rest when the job ends, so every job sees the same move and nothing a job
    sends changes what a later one meets (``avatar_station.robot``)."""
    shift_yaw: Annotated[float, Field(ge=-3.2, le=3.2)] = 0.0
    perception_error: Annotated[float, Field(ge=0.0, le=0.5)] = 0.0
    perception_seed: Annotated[int, Field(ge=0, lt=2**63)] = 0
    perception_noise: Annotated[float, Field(ge=0.0, le=0.1)] = 0.0
    """Standard deviation (m) of a fresh horizontal error drawn at each perception, on top of the fixed
    ``perception_error``."""
    uncertainty: Annotated[float, Field(gt=0.0, le=0.5)] = 0.03
    """The perception uncertainty the avatar assumes (m): the spread of the randomized learning world and
    the half-width of the learned goal's horizontal bounds."""

    @model_validator(mode="after")
    def _finite_shift(self) -> WorldSettings:
        if any(abs(v) > 2 * TABLE_HALF for v in self.shift):
            raise ValueError(f"world.shift beyond {2 * TABLE_HALF:g} m moves every object off the table")
        return self


ReplanMode = Literal["belief", "reperceive", "robot"]
"""How the avatar re-plans after a failed deployment (module docstring; ``avatar_station.replan``)."""


class RobotSettings(BaseModel):
    """The robot driver the avatar talks to (``avatar_station.robot_client``), and, for the child it starts,
    the simulated world that child runs."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    attach: bool = False
    """False: start ``mmt-robot`` as a child process on ``world`` (restarted when it exits). True: attach
    to a driver already running (a hardware driver, or ``mmt-robot`` under its own service)."""
    zenoh: ZenohSettings | None = None
    """The avatar's session for the robot's local keys. Default: a child connects to a Unix socket in the
    state folder; attached, the avatar listens on ``ROBOT_ENDPOINT`` (where ``mmt-robot`` connects by
    default)."""
    timeout: Annotated[float, Field(gt=0.0, le=600.0)] = 5.0
    """Seconds to wait for a reply to a state query or a quick command."""
    execute_timeout: Annotated[float, Field(gt=0.0, le=3600.0)] = 300.0
    """Seconds to wait for an executed trajectory's reply."""
    retry: Annotated[float, Field(gt=0.0, le=60.0)] = 0.5
    """Seconds between looks while the robot is unreachable (a job waits for it, then resumes)."""
    restart_delay: Annotated[float, Field(ge=0.0, le=600.0)] = 0.5
    """Seconds before a child that exited is started again (doubling while it keeps exiting, up to 30)."""
    pace: Annotated[float, Field(ge=0.0, le=10.0)] = 0.0
    """The child's execution pace (``RobotDriverConfig.pace``; 1: trajectories take their real time)."""
    world: WorldSettings = Field(default_factory=WorldSettings)


def _robot_zenoh() -> ZenohSettings:
    return ZenohSettings(connect=[ROBOT_ENDPOINT])


class RobotDriverConfig(BaseModel):
    """The robot driver's own settings (``mmt-robot --config``, :mod:`avatar_station.robot_driver`): its
    Zenoh session (default: connect to the avatar's robot endpoint) and the simulated world it runs."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    zenoh: ZenohSettings = Field(default_factory=_robot_zenoh)
    world: WorldSettings = Field(default_factory=WorldSettings)
    pace: Annotated[float, Field(ge=0.0, le=10.0)] = 0.0
    """Executing a trajectory takes at least ``pace`` times its duration (1: real time, as a robot does;
    0: as fast as the simulation runs)."""
    parent_pid: Annotated[int, Field(ge=0)] = 0
    """Exit when this process is gone (0: never; ``--parent-pid`` sets it)."""


class PipelineSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    max_attempts: Annotated[int, Field(ge=1, le=20)] = 3
    """Upper limit on deployments per job (a job may ask for fewer)."""
    replan_mode: ReplanMode = "belief"
    belief_particles: Annotated[int, Field(ge=8, le=1024)] = 128
    """M, the pose hypotheses of the belief (each costs one farm roll-out when an attempt is explained)."""
    check_draws: Annotated[int, Field(ge=1, le=64)] = 8
    """Belief draws the noise-free plan is simulated against in the check (robust success)."""
    check_success: Annotated[float, Field(gt=0.0, le=1.0)] = 0.25
    """The share of those draws the plan must grasp in to count as a success in simulation. A quarter, so
    that a first attempt can pass against a wide prior: the box's DMP decoded at the mean of a belief
    with 2, 3, 4 cm stated grasps in 81 %, 58 %, 35 % of its hypotheses, the cylinder's in 48 %, 23 %,
    10 % (48 draws each), and learning against a symmetric belief does not raise that much (no grasp is
    robust to a spread wider than the object's tolerance). Such a plan is deployed, fails or not, and the
    evidence narrows the belief; against a narrowed belief the same share is met at once."""
    robot_max_updates: Annotated[int, Field(ge=1, le=200)] = 10
    """``robot`` mode: learner updates on the robot per re-plan (each executes its roll-outs there)."""
    replan_learn_goal: bool = Field(
        default=True, validation_alias=AliasChoices("replan_learn_goal", "replan_goal_learning")
    )
    """Whether re-planning learns the goal too (with a learner that can). ``replan_goal_learning``, its
    name before the learning settings had one set of names, is still read."""
    replan_max_updates: Annotated[int, Field(ge=1, le=1000)] = 100
    task_step_max_updates: Annotated[int, Field(ge=1, le=1000)] = 30
    """A task of several steps: learning updates per failing step and plan at most (the job's own
    ``max_updates`` if lower). The places of the tower learned in 3 to 13 updates in the experiments
    (docs/results/tasks); a step that does not learn within this is not deployed, and the job says so."""
    world_interval: Annotated[float, Field(gt=0.0, le=3600.0)] = 5.0
    """Seconds between WorldState publications (one is also sent after every perception)."""

    @model_validator(mode="before")
    @classmethod
    def _no_oracle(cls, data: object) -> object:
        """``replan_world`` is gone (it could make re-planning learn against the true pose); say so and
        what replaced it, and refuse the oracle by name."""
        if isinstance(data, dict):
            if "replan_world" in data:
                raise ValueError(
                    f"pipeline.replan_world ({data['replan_world']!r}) was removed: the avatar no longer "
                    "re-plans against the object's true pose; set pipeline.replan_mode to 'belief' (the "
                    "default), 'reperceive' or 'robot'"
                )
            if data.get("replan_mode") in ("oracle", "true"):
                raise ValueError(
                    f"pipeline.replan_mode {data['replan_mode']!r} reads the object's true pose, which the "
                    "avatar cannot know: it exists only as mmt-experiment belief's 'oracle' mode; choose "
                    "'belief', 'reperceive' or 'robot'"
                )
        return data


class AvatarConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    site: Annotated[str, Field(pattern=r"^[a-z][a-z0-9_\-]{0,31}$")] = "avatar"
    store: Path = Path("avatar.sqlite")
    expected_delay: Annotated[float, Field(ge=0.0, le=86_400.0)] = 0.001
    """Expected one-way delay to the operator site, seconds (the scenario's)."""
    max_message_size: Annotated[int, Field(ge=1024, le=16 * 1024 * 1024)] = 64 * 1024
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    zenoh: ZenohSettings = Field(default_factory=_default_zenoh)
    http: AvatarHttp = Field(default_factory=AvatarHttp)
    farm: FarmConfig = Field(default_factory=FarmConfig)
    robot: RobotSettings = Field(default_factory=RobotSettings)
    pipeline: PipelineSettings = Field(default_factory=PipelineSettings)

    @model_validator(mode="before")
    @classmethod
    def _old_world_table(cls, data: Any) -> Any:
        """``[world]`` is read as ``[robot.world]`` (its name before the robot was its own process)."""
        if not isinstance(data, dict) or "world" not in data:
            return data
        data = dict(data)
        world = data.pop("world")
        robot = data.get("robot")
        robot = {} if robot is None else robot
        if isinstance(robot, RobotSettings):
            robot = robot.model_dump(exclude_unset=True)
        if not isinstance(robot, dict):
            return data  # the field's own validation names the problem
        if "world" in robot:
            raise ValueError("give robot.world only: [world] is its old name, and both are set")
        data["robot"] = {**robot, "world": world}
        return data

    @property
    def world(self) -> WorldSettings:
        """The robot's world settings (``robot.world``; the scene is also what the farm simulates)."""
        return self.robot.world

    @model_validator(mode="after")
    def _farm_simulates_the_world_scene(self) -> AvatarConfig:
        """The farm simulates the robot's scene: ``farm.scene`` follows ``robot.world.scene`` (set that)."""
        if self.farm.scene != self.world.scene:
            if "scene" in self.farm.model_fields_set:
                raise ValueError(
                    f"farm.scene ({self.farm.scene!r}) differs from world.scene ({self.world.scene!r}); "
                    "the farm simulates the robot's scene: set robot.world.scene (or world.scene) only"
                )
            self.farm = self.farm.model_copy(update={"scene": self.world.scene})
        return self
