"""The fallback path of the fused rollout (kernels/rollout.py), for any network size: per step, an input
kernel, the per-layer kernels of kernels/ensemble_mlp.py (ensemble_step) and a reward kernel, with
one compiled module for every network shape (the tiled path compiles one per shape).

Shapes: E members, B environments, S slots per member (= N sequences), T steps, obs_dim D, act_dim A;
planes = E (fixed mode) or 1 (random mode).
"""

from __future__ import annotations

import warp as wp

from .ensemble_mlp import EnsembleMLPParams, ensemble_step
from .rollout_common import _env_of, _noise_key, _noise_of_key, _plane_row, _slot_sequence, _step_reward, _step_seed
from .rollout_tiling import RolloutWorkspace

wp.set_module_options({"enable_backward": False})


@wp.kernel
def _fallback_inputs(
    # In:
    start_in: wp.array2d(dtype=float),
    actions_in: wp.array2d(dtype=float),
    slots_in: wp.array2d(dtype=wp.int32),
    counts_in: wp.array(dtype=wp.int32),
    xi_in: wp.array2d(dtype=float),
    seed_in: wp.array(dtype=wp.int32),
    n_particles: int,
    t: int,
    n_steps: int,
    random_mode: int,
    noise: int,  # 0: none (deterministic head), 1: drawn, 2: from xi_in
    # Out:
    obs_out: wp.array3d(dtype=float),
    act_out: wp.array3d(dtype=float),
    xi_out: wp.array3d(dtype=float),
):
    """Per-step inputs of slot s of member e; launch dim (E, S). obs_out is written at t == 0 only."""
    e, s = wp.tid()
    table_value = int(-1)
    if random_mode != 0:
        table_value = slots_in[e, s]
    seq = _slot_sequence(s, table_value, counts_in[e], random_mode)
    n_seq = actions_in.shape[0]
    d = obs_out.shape[2]
    a = act_out.shape[2]
    if t == 0:
        b = _env_of(seq, n_particles)
        for j in range(d):
            v = float(0.0)
            if b >= 0:
                v = start_in[b, j]
            obs_out[e, s, j] = v
    for j in range(a):
        v = float(0.0)
        if seq >= 0:
            v = actions_in[seq, t * a + j]
        act_out[e, s, j] = v
    if noise == 1:
        step_seed = _step_seed(seed_in[0], e, t, n_steps)
        for j in range(d):
            xi_out[e, s, j] = _noise_of_key(_noise_key(seq, j, d), step_seed)
    elif noise == 2:
        for j in range(d):
            v = float(0.0)
            if seq >= 0:
                v = xi_in[e * n_seq + seq, t * d + j]
            xi_out[e, s, j] = v


@wp.kernel
def _fallback_reward(
    # In:
    obs_in: wp.array3d(dtype=float),
    act_in: wp.array3d(dtype=float),
    slots_in: wp.array2d(dtype=wp.int32),
    counts_in: wp.array(dtype=wp.int32),
    task_id: int,
    t: int,
    random_mode: int,
    write_obs: int,
    # Out:
    step_rewards_out: wp.array3d(dtype=float),
    obs_out: wp.array2d(dtype=float),
):
    """Reward (and observation) of step t for slot s of member e; launch dim (E, S)."""
    e, s = wp.tid()
    table_value = int(-1)
    if random_mode != 0:
        table_value = slots_in[e, s]
    seq = _slot_sequence(s, table_value, counts_in[e], random_mode)
    if seq < 0:
        return
    plane = e
    if random_mode != 0:
        plane = 0
    d = obs_in.shape[2]
    step_rewards_out[plane, t, seq] = _step_reward(task_id, obs_in[e], act_in[e], s, d)
    if write_obs != 0:
        row = _plane_row(seq, plane, step_rewards_out.shape[2])
        for j in range(d):
            obs_out[row, t * d + j] = obs_in[e, s, j]


def launch_fallback(
    params: EnsembleMLPParams,
    ws: RolloutWorkspace,
    task_id: int,
    start: wp.array,
    actions2: wp.array,
    xi2: wp.array,
    seed_arr: wp.array,
    draw: bool,
    obs2: wp.array,
    write_obs: bool,
) -> None:
    """Per step: inputs, the per-layer network step of kernels/ensemble_mlp.py, reward (L + 3 launches),
    into ws.step_rewards (planes, T, N).

    Args:
        task_id: the task's kernels.rewards.REWARD_IDS entry (check_task_arrays).
        start: (B, D) start observations; actions2: (N, T A) actions.
        xi2: (E N, T D) given noise (read when not draw); seed_arr: (1,) int32 seed (read when draw).
        obs2: (planes N, T D) written with the predictions when write_obs.
    """
    obs_a, obs_b, act, xi_buf, scratch = ws.fallback
    e, n = params.ensemble_size, ws.n_seq
    random_mode = int(ws.member_mode == "random")
    noise = 0 if not params.gaussian else (1 if draw else 2)
    device = params.device
    for t in range(ws.n_steps):
        wp.launch(
            _fallback_inputs,
            dim=(e, n),
            inputs=[start, actions2, ws.slots, ws.counts, xi2, seed_arr, ws.n_particles, t, ws.n_steps, random_mode, noise],
            outputs=[obs_a, act, xi_buf],
            device=device,
        )
        ensemble_step(params, obs_a, act, obs_b, xi=xi_buf if params.gaussian else None, scratch=scratch)
        wp.launch(
            _fallback_reward,
            dim=(e, n),
            inputs=[obs_b, act, ws.slots, ws.counts, task_id, t, random_mode, int(write_obs)],
            outputs=[ws.step_rewards, obs2],
            device=device,
        )
        obs_a, obs_b = obs_b, obs_a
