"""How the seed-2 walker ensembles predict the dataset's own lying states, and how the planner's actions
there differ from the dataset's (the numbers in plan_disagreement.md's last section).

    python results/penalty_walker_cpu_2026-12-18/lying_data.py   # models and episodes under /tmp/study

Open loop over 0.5 s from every 10th control step of the dataset's episodes where the torso is below
0.35 m, with the dataset's own actions: predicted (members' mean) against recorded torso height.
"""
import sys

import numpy as np
import torch

sys.path.insert(0, "tools")
import plan_disagreement as pd  # noqa: E402

from warpmb.backends import make_learned_dynamics  # noqa: E402
from warpmb.backends.protocol import StartStates  # noqa: E402
from warpmb.config import paper_planner  # noqa: E402
from warpmb.data import Dataset, subsample  # noqa: E402
from warpmb.tasks import get_task  # noqa: E402
from warpmb.train import load_checkpoint  # noqa: E402

DET = "/tmp/study/penwalker/models/walker-walk-det-f0a3e8a7f28e754a/model.pt"
STOCH = "/tmp/study/stochwalker/models/walker-walk-stoch-454fe76da3c530b9/model.pt"
EPISODE = "/tmp/study/penwalker/evals/walker-walk-a17f932a440861c8/u00012000/episode_0.npz"  # lambda 0, seed 2
task = get_task("walker-walk")
H = task.obs_slice("height").start
ds = Dataset.load("/tmp/study/data/walker-walk")

for path in (DET, STOCH):
    model, info = load_checkpoint(path, "cpu")
    dyn = make_learned_dynamics(model, task, "torch", seed=0)
    T = int(round(0.5 / model.dt))
    for split in ("train", "test"):
        for levels, sel in (([0], "stays"), ([1, 2, 3, 4], "stays"), ([1, 2, 3, 4], "rises")):
            eps = subsample(ds.split(split, levels), ds.base_dt, model.dt)
            obs, act = np.asarray(eps.obs), np.asarray(eps.actions)
            h = obs[..., H]
            stride = max(1, int(round(0.1 / model.dt)))
            starts = [(i, t) for i in range(len(obs)) for t in range(0, obs.shape[1] - T - 1, stride)
                      if h[i, t] < 0.35 and (h[i, t:t + T + 1].max() < 0.5 if sel == "stays" else h[i, t + T] > 0.8)]
            if not starts:
                print(f"{info['task']} {path.split('/')[-2][12:17]} {split} levels {levels}: no lying start whose torso {sel}")
                continue
            o0 = torch.tensor(np.stack([obs[i, t] for i, t in starts]), dtype=torch.float32)
            a = torch.tensor(np.stack([act[i, t:t + T] for i, t in starts])[:, None], dtype=torch.float32)
            ph = dyn.rollout(StartStates(o0, None, None), a, need_obs=True).obs[:, 0, -1, H].numpy()
            th = np.array([h[i, t + T] for i, t in starts])
            print(f"{path.split('/')[-2][12:17]} {split} levels {levels}, lying starts whose torso {sel} over 0.5 s "
                  f"({len(starts)}): predicted torso after 0.5 s {ph.mean():.2f} [{ph.min():.2f}, {ph.max():.2f}], "
                  f"recorded {th.mean():.2f} [{th.min():.2f}, {th.max():.2f}]")

eps = ds.split("train")
obs, act = np.asarray(eps.obs), np.asarray(eps.actions)
print(f"dataset train split: highest torso {obs[..., H].max():.2f} m over {obs.shape[0]} episodes")
for lv in sorted(ds.levels):
    e = ds.split("train", [lv])
    o2, a2 = np.asarray(e.obs), np.asarray(e.actions)
    lying = o2[:, :-1, H] < 0.35
    print(f"dataset level {lv}: actions at lying states {lying.sum()} (base steps of {ds.base_dt} s), |a| > 0.99 "
          f"{(np.abs(a2[lying]) > 0.99).mean():.1%}, mean |a| {np.abs(a2[lying]).mean():.2f}, mean |a(t+1) - a(t)| "
          f"per base step {np.abs(np.diff(a2, axis=1))[lying[:, :-1]].mean():.3f}")
model, info = load_checkpoint(DET, "cpu")
cfg = paper_planner(task.domain).replace(plan_dt=float(info["dt"]))
dyn = make_learned_dynamics(model, task, "torch", seed=0)
z = np.load(EPISODE)
for t in (200, 400):
    d = pd.disagreement_at(dyn, task, cfg, z["observations"][t], warm=3, seed=t)
    A = d["actions"][0].numpy()
    print(f"det planner's 200 samples at lambda 0 episode_0 step {t}: |a| > 0.99 {(np.abs(A) > 0.99).mean():.1%}, "
          f"mean |a| {np.abs(A).mean():.2f}, mean |a(t+1) - a(t)| per {cfg.plan_dt} s {np.abs(np.diff(A, axis=1)).mean():.3f}")
ea = z["actions"][150:]
print(f"the det agent's executed actions at lambda 0 episode_0 steps 150-999 (lying): |a| > 0.99 "
      f"{(np.abs(ea) > 0.99).mean():.1%}, mean |a| {np.abs(ea).mean():.2f}")
