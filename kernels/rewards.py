"""The tasks' dense rewards as Warp functions, for use inside rollout kernels.

Each task's reward is the Warp twin of its torch ``_reward`` (tasks/<domain>.py) followed by the
clamp of ``Task.reward``, built from the same pieces as tasks/rewards.py: dm_control's
``tolerance`` with gaussian, linear and quadratic sigmoids, bounds and margin. One dispatcher,
``reward_of(task_id, obs, act, row)``, selects the task by a run-time id (``REWARD_IDS``), so every
task shares one compiled kernel; ``obs`` and ``act`` are anything indexable as ``x[row, j]``: a 2-D
array, or a shared-memory tile (read per thread with no synchronization), so the same function serves
the fused rollout kernel, the per-step fallback and the test kernel here.

NaN semantics follow torch: comparisons with NaN are false in both, so a NaN reaches the reward
where torch's would (gaussian sigmoids, products) and not where torch's ``where`` drops it (linear
and quadratic sigmoids); the clamp keeps NaN (torch.clamp does, fmin/fmax would not). A rollout
that must report divergence whatever the task checks the whole state itself (kernels/rollout.py).

Shapes: N rows, obs_dim D, act_dim A (``REWARD_DIMS``).
"""

from __future__ import annotations

from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})

REWARD_IDS: dict[str, int] = {
    "cartpole-swingup": 0,
    "finger-spin": 1,
    "ball_in_cup-catch": 2,
    "walker-stand": 3,
    "walker-walk": 4,
    "walker-run": 5,
    "humanoid-stand": 6,
}
"""Run-time id of each task's reward, by the task names of warpmb.tasks."""

REWARD_DIMS: dict[str, tuple[int, int]] = {
    "cartpole-swingup": (5, 1),
    "finger-spin": (9, 2),
    "ball_in_cup-catch": (8, 2),
    "walker-stand": (25, 6),
    "walker-walk": (25, 6),
    "walker-run": (25, 6),
    "humanoid-stand": (67, 21),
}
"""(obs_dim, act_dim) each reward reads; the host functions check arrays against it."""

SIGMOID_GAUSSIAN = wp.constant(0)
SIGMOID_LINEAR = wp.constant(1)
SIGMOID_QUADRATIC = wp.constant(2)

# Constants of the task files (tests/test_kernel_rewards.py checks the rewards against them).
_CARTPOLE_CART_MARGIN = wp.constant(2.0)  # [m]
_CARTPOLE_ANGULAR_VELOCITY_MARGIN = wp.constant(5.0)  # [rad/s]
_FINGER_SPIN_VELOCITY = wp.constant(15.0)  # [rad/s], spinning in the negative direction
_CUP_TARGET_OFFSET_Z = wp.constant(0.6 - 0.05 - 0.2)  # [m] cup z + target site z - ball z at rest
_CUP_IN_TARGET = wp.constant(0.05 - 0.025)  # [m] target half-size minus ball radius
_CUP_STRING_LENGTH = wp.constant(0.3)  # [m]
_WALKER_STAND_HEIGHT = wp.constant(1.2)  # [m]
_WALKER_WALK_SPEED = wp.constant(1.0)  # [m/s]
_WALKER_RUN_SPEED = wp.constant(8.0)  # [m/s]
_HUMANOID_STAND_HEIGHT = wp.constant(1.4)  # [m]
_HUMANOID_ACT_DIM = wp.constant(21)


def reward_id(task_name: str) -> int:
    """The run-time reward id of ``task_name``; ValueError listing the known names otherwise."""
    if task_name not in REWARD_IDS:
        raise ValueError(f"no Warp reward for task {task_name!r}; known: {', '.join(REWARD_IDS)}")
    return REWARD_IDS[task_name]


# ------------------------------------------------------------------------------------ tolerance
@wp.func
def sigmoid(d: float, value_at_1: float, kind: int) -> float:
    """1 at d == 0 and value_at_1 at |d| == 1 (d: distance in margins), as tasks/rewards.py.

    The shape constants are computed in float64 and rounded once, as torch rounds the Python float.
    """
    if kind == SIGMOID_GAUSSIAN:
        scale = float(wp.sqrt(wp.float64(-2.0) * wp.log(wp.float64(value_at_1))))
        z = d * scale
        return wp.exp(-0.5 * (z * z))
    if kind == SIGMOID_LINEAR:
        scaled = d * float(wp.float64(1.0) - wp.float64(value_at_1))
        if wp.abs(scaled) < 1.0:
            return 1.0 - scaled
        return 0.0
    # quadratic
    scaled = d * float(wp.sqrt(wp.float64(1.0) - wp.float64(value_at_1)))
    if wp.abs(scaled) < 1.0:
        return 1.0 - scaled * scaled
    return 0.0


@wp.func
def tolerance(x: float, lower: float, upper: float, margin: float, kind: int, value_at_margin: float) -> float:
    """dm_control's rewards.tolerance: 1 for lower <= x <= upper, value_at_margin one margin away."""
    in_bounds = x >= lower and x <= upper
    if margin == 0.0:
        if in_bounds:
            return 1.0
        return 0.0
    if in_bounds:
        return 1.0
    diff = x - upper
    if x < lower:
        diff = lower - x
    return sigmoid(diff / margin, value_at_margin, kind)


@wp.func
def clamp_unit(r: float) -> float:
    """Clamp to [0, 1] keeping NaN, as torch.clamp (wp.min/wp.max would turn NaN into a bound)."""
    if wp.isnan(r):
        return r
    return wp.min(wp.max(r, 0.0), 1.0)


# ------------------------------------------------------------------------------- task rewards
@wp.func
def cartpole_reward(obs: Any, act: Any, row: int, task_param: float) -> float:
    """tasks/cartpole.py: upright * centered * small_control * small_velocity (unclamped)."""
    upright = (obs[row, 1] + 1.0) / 2.0
    centered = (1.0 + tolerance(obs[row, 0], 0.0, 0.0, _CARTPOLE_CART_MARGIN, SIGMOID_GAUSSIAN, 0.1)) / 2.0
    small_control = tolerance(act[row, 0], 0.0, 0.0, 1.0, SIGMOID_QUADRATIC, 0.0)
    small_control = (4.0 + small_control) / 5.0
    small_velocity = tolerance(obs[row, 4], 0.0, 0.0, _CARTPOLE_ANGULAR_VELOCITY_MARGIN, SIGMOID_GAUSSIAN, 0.1)
    small_velocity = (1.0 + small_velocity) / 2.0
    return upright * centered * small_control * small_velocity


@wp.func
def finger_reward(obs: Any, act: Any, row: int, task_param: float) -> float:
    """tasks/finger.py: linear ramp from hinge velocity 0 to -15 rad/s (unclamped)."""
    return tolerance(
        obs[row, 6], -wp.inf, -_FINGER_SPIN_VELOCITY, _FINGER_SPIN_VELOCITY, SIGMOID_LINEAR, 0.0
    )


@wp.func
def ball_in_cup_reward(obs: Any, act: Any, row: int, task_param: float) -> float:
    """tasks/ball_in_cup.py: gaussian of the ball-to-target distance (unclamped)."""
    dx = obs[row, 0] - obs[row, 2]
    dz = obs[row, 1] + _CUP_TARGET_OFFSET_Z - obs[row, 3]
    dist = wp.sqrt(dx * dx + dz * dz)
    return tolerance(dist, 0.0, _CUP_IN_TARGET, _CUP_STRING_LENGTH, SIGMOID_GAUSSIAN, 0.1)


@wp.func
def walker_reward(obs: Any, act: Any, row: int, move_speed: float) -> float:
    """tasks/walker.py: stand reward, times the move reward unless move_speed == 0 (unclamped)."""
    height = obs[row, 14]
    upright = obs[row, 0]
    speed = obs[row, 24]
    standing = tolerance(height, _WALKER_STAND_HEIGHT, wp.inf, _WALKER_STAND_HEIGHT / 2.0, SIGMOID_GAUSSIAN, 0.1)
    stand_reward = (3.0 * standing + (1.0 + upright) / 2.0) / 4.0
    if move_speed == 0.0:
        return stand_reward
    move = tolerance(speed, move_speed, wp.inf, move_speed / 2.0, SIGMOID_LINEAR, 0.5)
    return stand_reward * (5.0 * move + 1.0) / 6.0


@wp.func
def humanoid_reward(obs: Any, act: Any, row: int, task_param: float) -> float:
    """tasks/humanoid.py: small_control * standing * upright * dont_move (unclamped)."""
    standing = tolerance(
        obs[row, 21], _HUMANOID_STAND_HEIGHT, wp.inf, _HUMANOID_STAND_HEIGHT / 4.0, SIGMOID_GAUSSIAN, 0.1
    )
    upright = tolerance(obs[row, 36], 0.9, wp.inf, 1.9, SIGMOID_LINEAR, 0.0)
    control = float(0.0)
    for j in range(_HUMANOID_ACT_DIM):
        control += tolerance(act[row, j], 0.0, 0.0, 1.0, SIGMOID_QUADRATIC, 0.0)
    small_control = (4.0 + control / float(_HUMANOID_ACT_DIM)) / 5.0
    dont_move = (
        tolerance(obs[row, 37], 0.0, 0.0, 2.0, SIGMOID_GAUSSIAN, 0.1)
        + tolerance(obs[row, 38], 0.0, 0.0, 2.0, SIGMOID_GAUSSIAN, 0.1)
    ) / 2.0
    return small_control * standing * upright * dont_move


_TASK_FUNCS: dict[str, tuple[wp.Function, float]] = {
    "cartpole-swingup": (cartpole_reward, 0.0),
    "finger-spin": (finger_reward, 0.0),
    "ball_in_cup-catch": (ball_in_cup_reward, 0.0),
    "walker-stand": (walker_reward, 0.0),
    "walker-walk": (walker_reward, float(_WALKER_WALK_SPEED)),
    "walker-run": (walker_reward, float(_WALKER_RUN_SPEED)),
    "humanoid-stand": (humanoid_reward, 0.0),
}


@wp.func
def reward_of(task_id: int, obs: Any, act: Any, row: int) -> float:
    """Task.reward of row ``row`` for the task with id ``task_id`` (REWARD_IDS), in [0, 1] or NaN.

    For arrays (indices are checked at run time); kernels over tiles use task_reward_func.
    obs: indexable as obs[row, j], j < obs_dim; act: as act[row, j], j < act_dim (REWARD_DIMS).
    An unknown id gives NaN (the host functions reject it before launch).
    """
    r = float(wp.nan)
    if task_id == 0:
        r = cartpole_reward(obs, act, row, 0.0)
    elif task_id == 1:
        r = finger_reward(obs, act, row, 0.0)
    elif task_id == 2:
        r = ball_in_cup_reward(obs, act, row, 0.0)
    elif task_id == 3:
        r = walker_reward(obs, act, row, 0.0)
    elif task_id == 4:
        r = walker_reward(obs, act, row, _WALKER_WALK_SPEED)
    elif task_id == 5:
        r = walker_reward(obs, act, row, _WALKER_RUN_SPEED)
    elif task_id == 6:
        r = humanoid_reward(obs, act, row, 0.0)
    return clamp_unit(r)


def task_reward_func(task_name: str) -> tuple[wp.Function, float]:
    """(reward function, move_speed) of ``task_name``, for kernels that fix the task at compile time.

    The function has the signature ``(obs, act, row, task_param) -> float`` and returns the
    unclamped reward (apply clamp_unit); task_param is the walker's move speed, ignored by the
    other tasks. Tile arguments are bounds-checked at compile time, so a
    kernel over (rows, D) tiles must call its own task's function, not the run-time dispatcher.
    """
    reward_id(task_name)
    return _TASK_FUNCS[task_name]


# ------------------------------------------------------------------------------- host function
@wp.kernel
def _task_reward(
    # In:
    obs_in: wp.array2d(dtype=float),
    act_in: wp.array2d(dtype=float),
    task_id: int,
    # Out:
    reward_out: wp.array(dtype=float),
):
    """Launch dim (N,)."""
    n = wp.tid()
    reward_out[n] = reward_of(task_id, obs_in, act_in, n)


def check_task_arrays(task_name: str, obs_dim: int, act_dim: int) -> int:
    """The reward id of ``task_name`` after checking the widths it reads; ValueError otherwise."""
    tid = reward_id(task_name)
    want = REWARD_DIMS[task_name]
    if (obs_dim, act_dim) != want:
        raise ValueError(
            f"{task_name} reads obs_dim, act_dim = {want}, got {(obs_dim, act_dim)}"
        )
    return tid


def task_reward(task_name: str, obs: wp.array, act: wp.array, reward_out: wp.array) -> None:
    """Task.reward of N rows on Warp's device (the test and reference path of reward_of).

    Args:
        task_name: one of REWARD_IDS.
        obs: (N, D) float32 observations, D = REWARD_DIMS[task_name][0].
        act: (N, A) float32 actions, A = REWARD_DIMS[task_name][1].
        reward_out: (N,) float32, written with the rewards, in [0, 1] (NaN where torch gives NaN).
    """
    for name, arr in (("obs", obs), ("act", act)):
        if arr.ndim != 2 or arr.dtype != wp.float32:
            raise ValueError(f"{name} must be a 2-D float32 array, got {arr.dtype} {tuple(arr.shape)}")
    n = obs.shape[0]
    tid = check_task_arrays(task_name, obs.shape[1], act.shape[1])
    if act.shape[0] != n:
        raise ValueError(f"act must have {n} rows like obs, got {act.shape[0]}")
    if reward_out.ndim != 1 or reward_out.shape[0] != n or reward_out.dtype != wp.float32:
        raise ValueError(f"reward_out must be a float32 array of shape ({n},), got {reward_out.dtype} {reward_out.shape}")
    wp.launch(_task_reward, dim=n, inputs=[obs, act, tid], outputs=[reward_out], device=obs.device)
