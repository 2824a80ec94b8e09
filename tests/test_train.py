"""Training (warpmb.train, warpmb.losses, warpmb.checkpoints): losses, input noise, schedule, windows at
every base-step offset, checkpoints, resume, divergence, CLI.

Everything runs on a synthetic 5-dimensional linear system with one action (two coupled damped
oscillators and a first-order lag), written through the Dataset API as a "cartpole-swingup" dataset
(the task's observation and action widths: 5 and 1), so no simulator runs.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import scipy.linalg
import torch

from warpmb import checkpoints as C
from warpmb import losses as L
from warpmb import metrics
from warpmb import train as T
from warpmb.config import TrainConfig, paper_train_config
from warpmb.data import Dataset, Episodes
from warpmb.ensemble import EnsembleMLP

TASK = "cartpole-swingup"
BASE_DT = 0.01


def _linear_system() -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time ds/dt = A s + B u of s = (q1, v1, q2, v2, y)."""
    w1, w2, c1, c2, k, tau = 2 * np.pi, 2 * np.pi * 1.6, 0.4, 0.3, 10.0, 0.3
    a, b = np.zeros((5, 5)), np.zeros((5, 1))
    a[0, 1], a[1, 0], a[1, 1], b[1, 0] = 1, -w1 ** 2, -c1, 5.0
    a[2, 3], a[3, 2], a[3, 3], a[3, 0] = 1, -w2 ** 2, -c2, k
    a[4, 4], b[4, 0] = -1 / tau, 1 / tau
    return a, b


def synthetic_episodes(n: int = 25, k: int = 100, *, obs_noise: float = 0.0, seed: int = 0,
                       hold: int = 5) -> Episodes:
    """n episodes of k base steps of the linear system, exact zero-order-hold discretisation at BASE_DT,
    piecewise-constant uniform actions (held ``hold`` steps), Gaussian observation noise of std obs_noise."""
    a, b = _linear_system()
    m = np.zeros((6, 6))
    m[:5, :5], m[:5, 5:] = a, b
    e = scipy.linalg.expm(m * BASE_DT)
    ad, bd = e[:5, :5], e[:5, 5:]
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 5)) * np.array([0.3, 2.0, 0.3, 2.0, 0.5])
    u = np.repeat(rng.uniform(-1, 1, (n, k // hold + 1, 1)), hold, axis=1)[:, :k]
    xs = [x]
    for t in range(k):
        x = x @ ad.T + u[:, t] @ bd.T
        xs.append(x)
    obs = np.stack(xs, 1) + obs_noise * rng.normal(size=(n, k + 1, 5))
    return Episodes(obs.astype(np.float32), u.astype(np.float32), np.zeros((n, k), np.float32),
                    np.zeros((n, k + 1, 2)), np.zeros((n, k + 1, 2)))


def synthetic_dataset(path, task: str = TASK, **kw) -> Dataset:
    """Writes a one-level synthetic dataset to ``path`` and reads it back through Dataset.load."""
    Dataset(task, BASE_DT, {0: synthetic_episodes(**kw)}, {}).save(path)
    return Dataset.load(path, task=task)


def tiny(**overrides) -> TrainConfig:
    kw = dict(hidden_layers=2, hidden_units=16, ensemble_size=2, horizon=3, updates=60, dt=0.02, batch_size=32,
              learning_rate=3e-3, log_every=10, checkpoint_every=20, input_noise=0.0)
    kw.update(overrides)
    return paper_train_config(TASK, kw.pop("model_type", "det"), **kw)


def _cli(data, tmp_path, *extra):
    return ["--task", TASK, "--data", str(data), "--out", str(tmp_path / "m.pt"), "--device", "cpu",
            "--hidden-units", "16", "--ensemble", "2", "--horizon", "2", "--updates", "40", "--dt", "0.02",
            "--batch-size", "32", "--log-every", "10", "--checkpoint-every", "20", "--no-progress", *extra]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("synthetic") / "data"
    synthetic_dataset(path, obs_noise=0.05)
    return path


# ------------------------------------------------------------------------------------------ pieces


def test_input_noise_has_the_data_covariance_shape():
    """lambda L_D omega has covariance lambda^2 Sigma_D, correlations included (a diagonal or a
    transposed factor would fail: the off-diagonal correlations are up to 0.8)."""
    g = torch.Generator().manual_seed(0)
    a = torch.randn(5, 5, generator=g, dtype=torch.float64)
    sigma = a @ a.T + 0.2 * torch.eye(5, dtype=torch.float64)
    chol = torch.linalg.cholesky(sigma)
    lam, n = 0.05, 400_000
    x = L.sample_input_noise(chol, lam, (4, n // 4), g).reshape(n, 5)
    emp = torch.cov(x.T)
    want = lam ** 2 * sigma
    d = torch.diag(sigma)
    se = lam ** 2 * torch.sqrt((d[:, None] * d[None, :] + sigma ** 2) / n)  # std error of a covariance entry
    assert torch.all((emp - want).abs() < 5 * se), ((emp - want) / se)
    assert torch.all(x.mean(0).abs() < 5 * lam * torch.sqrt(d / n))
    corr = sigma / torch.sqrt(d[:, None] * d[None, :])
    assert corr.fill_diagonal_(0).abs().max() > 0.5  # the test's covariance is far from diagonal


def test_training_draws_the_noise_from_the_datasets_cholesky_factor(data_dir, tmp_path, monkeypatch):
    ds = Dataset.load(data_dir)
    seen = []
    real = T.sample_input_noise

    def spy(chol, lam, shape, generator=None):
        seen.append((chol.clone(), lam, shape))
        return real(chol, lam, shape, generator)

    monkeypatch.setattr(T, "sample_input_noise", spy)
    T.train(tiny(input_noise=0.3, updates=10, checkpoint_every=10), ds, tmp_path / "m.pt", progress=False)
    want = torch.tensor(ds.stats(0.02).obs_chol, dtype=torch.float32)
    assert len(seen) == 10 and all(lam == 0.3 and shape == (2, 32) for _, lam, shape in seen)
    torch.testing.assert_close(seen[0][0], want, rtol=1e-6, atol=1e-7)


def _model(head="deterministic", e=2, seed=0, dt=0.02):
    torch.manual_seed(seed)
    m = EnsembleMLP(5, 1, ensemble_size=e, hidden_layers=2, hidden_units=16, head=head, dt=dt)
    m.set_normalization(torch.rand(6), torch.rand(6) + 0.5, torch.rand(5), torch.rand(5) + 0.5)
    return m


def test_multistep_loss_feeds_predictions_back_and_normalises_by_the_weights():
    model = _model()
    g = torch.Generator().manual_seed(1)
    obs_w, act_w = torch.randn(2, 7, 4, 5, generator=g), torch.randn(2, 7, 3, 1, generator=g)
    w = torch.rand(5, generator=g) + 0.1
    noise = 0.1 * torch.randn(2, 7, 5, generator=g)
    got = L.multistep_loss(model, obs_w, act_w, state_weight=w, noise=noise)
    x, errs = obs_w[:, :, 0], []
    for i in range(3):  # by hand: x^_{i+1} = x^_i + dt f(x^_i [+ noise at i = 0], u_i)
        f, _ = model(x + noise if i == 0 else x, act_w[:, :, i])
        x = x + 0.02 * f
        errs.append(((obs_w[:, :, i + 1] - x) ** 2 * w).mean(dim=(1, 2)))
    torch.testing.assert_close(got, torch.stack(errs).mean(0), rtol=1e-6, atol=0)
    # H = 1 with the standardised weight is the MSE of standardised derivative targets
    std = torch.rand(5, generator=g) + 0.5
    one = L.multistep_loss(model, obs_w[:, :, :2], act_w[:, :, :1], state_weight=1 / (0.02 * std) ** 2)
    f, _ = model(obs_w[:, :, 0], act_w[:, :, 0])
    delta = (obs_w[:, :, 1] - obs_w[:, :, 0]) / 0.02
    torch.testing.assert_close(one, (((delta - f) / std) ** 2).mean(dim=(1, 2)), rtol=1e-5, atol=0)


def test_gaussian_loss_is_the_one_step_nll_in_normalised_units():
    model = _model("gaussian")
    g = torch.Generator().manual_seed(2)
    obs_w, act_w = torch.randn(2, 9, 2, 5, generator=g), torch.randn(2, 9, 1, 1, generator=g)
    got = L.multistep_loss(model, obs_w, act_w)
    mean, std = model(obs_w[:, :, 0], act_w[:, :, 0])
    delta = (obs_w[:, :, 1] - obs_w[:, :, 0]) / 0.02
    nll = -torch.distributions.Normal(mean, std).log_prob(delta) - torch.log(model.out_std)
    torch.testing.assert_close(got, nll.mean(dim=(1, 2)), rtol=1e-5, atol=1e-6)
    # H = 2 feeds the mean back: step 2 scores x_2 given x^_1 = x_0 + dt mu
    obs3, act3 = torch.randn(2, 9, 3, 5, generator=g), torch.randn(2, 9, 2, 1, generator=g)
    m0, s0 = model(obs3[:, :, 0], act3[:, :, 0])
    x1 = obs3[:, :, 0] + 0.02 * m0
    m1, s1 = model(x1, act3[:, :, 1])
    l0 = -torch.distributions.Normal(m0, s0).log_prob((obs3[:, :, 1] - obs3[:, :, 0]) / 0.02)
    l1 = -torch.distributions.Normal(m1, s1).log_prob((obs3[:, :, 2] - x1) / 0.02)
    want = ((l0 + l1) / 2 - torch.log(model.out_std)).mean(dim=(1, 2))
    torch.testing.assert_close(L.multistep_loss(model, obs3, act3), want, rtol=1e-5, atol=1e-6)


def test_beta_nll_weights_each_term_by_the_detached_variance():
    """beta-NLL (Seitzer et al. 2022): each NLL term times sg[(sigma / std_Delta)^(2 beta)]. At beta = 1 the
    mean's gradient is that of 0.5 ((Delta - mu) / std_Delta)^2 (no 1 / sigma^2 in it); at beta = 0 it is
    the NLL's, which differs."""
    model = _model("gaussian")
    g = torch.Generator().manual_seed(3)
    obs_w, act_w = torch.randn(2, 9, 2, 5, generator=g), torch.randn(2, 9, 1, 1, generator=g)
    mean, std = model(obs_w[:, :, 0], act_w[:, :, 0])
    delta = (obs_w[:, :, 1] - obs_w[:, :, 0]) / 0.02
    nll = -torch.distributions.Normal(mean, std).log_prob(delta) - torch.log(model.out_std)
    w = (std / model.out_std).detach()
    torch.testing.assert_close(L.multistep_loss(model, obs_w, act_w, nll_beta=0.5), (nll * w).mean(dim=(1, 2)),
                               rtol=1e-5, atol=1e-6)
    mean_w = model.weights[-1]  # its first obs_dim columns produce the mean alone

    def mean_grad(loss):
        (grad,) = torch.autograd.grad(loss.sum(), mean_w)
        return grad[..., :5]
    mse = 0.5 * (((delta - mean) / model.out_std) ** 2).mean(dim=(1, 2))
    want = mean_grad(mse)
    torch.testing.assert_close(mean_grad(L.multistep_loss(model, obs_w, act_w, nll_beta=1.0)), want,
                               rtol=1e-4, atol=1e-7)
    assert not torch.allclose(mean_grad(L.multistep_loss(model, obs_w, act_w)), want, rtol=1e-2)
    # the option is checked, and a zero beta leaves the settings (and so the hashes) as they were
    assert "nll_beta" not in paper_train_config(TASK, "stoch").to_dict()
    assert paper_train_config(TASK, "stoch", nll_beta=0.5).to_dict()["nll_beta"] == 0.5
    with pytest.raises(ValueError, match="--nll-beta 0.5 applies to --model stoch only"):
        paper_train_config(TASK, "det", nll_beta=0.5)


def test_horizon_schedule_grows_linearly_from_one_to_h():
    hs = [L.horizon_at(u, 5, 100, True) for u in range(100)]
    assert hs[0] == 1 and hs[-1] == 5 and all(b - a in (0, 1) for a, b in zip(hs, hs[1:]))
    assert [hs.count(h) for h in range(1, 6)] == [20] * 5
    assert {L.horizon_at(u, 5, 100, False) for u in range(100)} == {5}


def test_members_draw_their_own_minibatches():
    g = torch.Generator().manual_seed(0)
    ep, t = L.sample_windows(400, 500, 5, 3, 256, g)
    assert ep.shape == t.shape == (3, 256) and int(ep.max()) < 400 and int(t.min()) >= 0 and int(t.max()) <= 495
    pairs = [set(zip(ep[e].tolist(), t[e].tolist())) for e in range(3)]
    # independent draws: 256 of 198,400 windows each, ~0.3 shared between two members on average
    assert all(len(pairs[a] & pairs[b]) < 5 for a in range(3) for b in range(a))
    ep, t = L.sample_windows(40, 50, 5, 3, 256, g)
    assert int(t.max()) <= 45
    obs, act = torch.randn(40, 51, 5), torch.randn(40, 50, 1)
    ow, aw = L.gather_windows(obs, act, ep, t, 5)
    assert ow.shape == (3, 256, 6, 5) and aw.shape == (3, 256, 5, 1)
    torch.testing.assert_close(ow[2, 7], obs[ep[2, 7], t[2, 7]:t[2, 7] + 6])
    torch.testing.assert_close(aw[1, 3], act[ep[1, 3], t[1, 3]:t[1, 3] + 5])


# ----------------------------------------------------------------------------------- the effect


def test_multistep_loss_lowers_the_multistep_mse(data_dir, tmp_path):
    """Noisy observations (std 0.05) bias a 1-step model and its errors compound over the 0.5 s
    (25-step) MSE; the 10-step loss fits the rollout. Measured here: 1-step ~0.13, 10-step ~0.05
    (the noise floor is ~0.045), ratio 0.39-0.42 over model seeds (0.38-0.58 over three data seeds;
    this test's data seed is fixed); a teacher-forced "multi-step" loss scores like the 1-step one
    (~0.13). Required: the 10-step mean over 2 seeds x 3 members at most 0.6 x the 1-step mean."""
    ds = Dataset.load(data_dir)
    test = ds.split("test")
    mse = {}
    for h in (1, 10):
        vals = []
        for seed in (0, 1):
            cfg = tiny(horizon=h, ensemble_size=3, updates=400, batch_size=64, seed=seed, log_every=50,
                       checkpoint_every=400)
            model, info = T.train(cfg, ds, tmp_path / f"h{h}_s{seed}.pt", progress=False)
            r = metrics.multistep_mse_detail(model, test, BASE_DT, 0.5, info["obs_var"])
            assert r.n_nonfinite == 0 and r.horizon_steps == 25
            vals.extend(r.per_member.tolist())
        mse[h] = float(np.mean(vals))
    assert mse[10] < 0.6 * mse[1], mse


# ------------------------------------------------------------------------------------ checkpoints


@pytest.mark.parametrize("model_type", ["det", "stoch"])
def test_reloaded_checkpoint_predicts_identically(data_dir, tmp_path, model_type):
    ds = Dataset.load(data_dir)
    cfg = tiny(model_type=model_type, updates=20, horizon=1 if model_type == "stoch" else 3, input_noise=0.01)
    model, info = T.train(cfg, ds, tmp_path / "m.pt", progress=False, dataset_path=str(data_dir))
    loaded, info2 = C.load_checkpoint(tmp_path / "m.pt", "cpu")
    g = torch.Generator().manual_seed(3)
    obs, act = torch.randn(2, 50, 5, generator=g), torch.randn(2, 50, 1, generator=g)
    with torch.no_grad():
        (m1, s1), (m2, s2) = model(obs, act), loaded(obs, act)
        assert torch.equal(m1, m2)
        assert (s1 is None and s2 is None) if model_type == "det" else torch.equal(s1, s2)
        xi = torch.randn(2, 50, 5, generator=g) if model_type == "stoch" else None
        assert torch.equal(model.step(obs, act, xi), loaded.step(obs, act, xi))
    assert info2["task"] == TASK and info2["dt"] == 0.02 and info2["updates_done"] == 20 and info2["finished"]
    assert info2["train"]["model_type"] == model_type and info2["train"]["input_noise"] == 0.01
    assert info2["model"]["head"] == ("deterministic" if model_type == "det" else "gaussian")
    assert "torch" in info2["versions"] and info2["dataset"]["path"] == str(data_dir)
    st = ds.stats(0.02)
    np.testing.assert_allclose(info2["normalization"]["obs_std"], st.obs_std, rtol=1e-6)
    np.testing.assert_allclose(info2["obs_var"], st.obs_std.astype(np.float64) ** 2, rtol=1e-6)
    torch.testing.assert_close(loaded.out_std, torch.tensor(st.delta_std))
    torch.testing.assert_close(loaded.in_mean, torch.tensor(np.concatenate([st.obs_mean, st.act_mean])))
    side = json.loads(C.losses_path(tmp_path / "m.pt").read_text())
    assert side["history"] == info2["history"] and [r["update"] for r in side["history"]] == [10, 20]


def test_a_log_std_head_trains_reloads_and_enters_the_settings(data_dir, tmp_path):
    """--std-param log-std through the CLI: the checkpoint keeps it (the reloaded model predicts the same
    stds, all below s_min + s_max = 0.101 in normalised units), and it enters the settings (so the hash)
    only where it is not the default."""
    assert T.main(_cli(data_dir, tmp_path, "--model", "stoch", "--horizon", "1", "--std-param", "log-std",
                       "--s-max", "0.1")) == 0
    model, info = C.load_checkpoint(tmp_path / "m.pt", "cpu")
    assert model.std_param == "log-std" and info["model"]["std_param"] == "log-std"
    assert info["train"]["std_param"] == "log-std"
    g = torch.Generator().manual_seed(3)
    obs, act = torch.randn(2, 50, 5, generator=g), torch.randn(2, 50, 1, generator=g)
    with torch.no_grad():
        std = model(obs, act)[1] / model.out_std
    assert float(std.max()) <= 0.101 * (1 + 1e-6)
    assert "std_param" not in paper_train_config(TASK, "stoch").to_dict()
    assert paper_train_config(TASK, "stoch", std_param="log-std").to_dict()["std_param"] == "log-std"
    spec = dict(info["model"])
    del spec["std_param"]  # as every checkpoint before the option: the std head
    assert C.build_model(spec).std_param == "std"


def test_a_truncated_checkpoint_is_refused(tmp_path, data_dir):
    T.train(tiny(updates=10, checkpoint_every=10), Dataset.load(data_dir), tmp_path / "m.pt", progress=False)
    raw = (tmp_path / "m.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="not a readable warpmb checkpoint"):
        C.load_checkpoint(tmp_path / "cut.pt")
    with pytest.raises(FileNotFoundError):
        C.load_checkpoint(tmp_path / "missing.pt")


def test_resume_continues_exactly_like_an_uninterrupted_run(data_dir, tmp_path, capsys):
    """Killed half-way (stop_after) and run again: the same weights, Adam state and random stream
    as one uninterrupted run (schedule and input noise on, so both depend on the restored state)."""
    ds = Dataset.load(data_dir)
    cfg = tiny(updates=80, schedule=True, horizon=4, input_noise=0.05)
    straight, info_a = T.train(cfg, ds, tmp_path / "a.pt", progress=False)
    T.train(cfg, ds, tmp_path / "b.pt", progress=False, stop_after=40)
    half = C.load_checkpoint(tmp_path / "b.pt")[1]
    assert half["updates_done"] == 40 and not half["finished"]
    capsys.readouterr()
    resumed, info_b = T.train(cfg, ds, tmp_path / "b.pt", progress=False)
    assert "resuming" in capsys.readouterr().err
    assert info_b["updates_done"] == 80 and info_b["finished"]
    assert info_b["history"] == info_a["history"]
    assert [r["update"] for r in info_b["history"]] == list(range(10, 81, 10))
    assert [r["horizon"] for r in info_b["history"]] == [1, 1, 2, 2, 3, 3, 4, 4]
    for (k, va), vb in zip(straight.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(va, vb), k


def test_cli_resume_extends_the_budget_and_a_finished_run_is_not_redone(data_dir, tmp_path, capsys):
    argv = _cli(data_dir, tmp_path)
    half = [*argv, "--updates", "20"]  # argparse keeps the last --updates
    assert T.main(half) == 0
    assert C.load_checkpoint(tmp_path / "m.pt")[1]["updates_done"] == 20
    assert T.main(argv) == 0
    info = C.load_checkpoint(tmp_path / "m.pt")[1]
    assert info["updates_done"] == 40 and [r["update"] for r in info["history"]] == [10, 20, 30, 40]
    assert all(math.isfinite(r["loss"]) for r in info["history"])
    mtime = (tmp_path / "m.pt").stat().st_mtime_ns
    capsys.readouterr()
    assert T.main(argv) == 0
    assert "nothing to do" in capsys.readouterr().err
    assert (tmp_path / "m.pt").stat().st_mtime_ns == mtime
    with pytest.raises(SystemExit) as e:  # other settings on the same checkpoint: refused
        T.main([*argv, "--horizon", "3", "--updates", "60"])
    assert e.value.code == 2
    assert "horizon: checkpoint 2, this command 3" in capsys.readouterr().err


# ------------------------------------------------------------------- windows at every base-step offset

# Losses of the first 30 updates (records every 10) on data_dir's data, captured with warpmb.train
# before windows could start at every base-step offset (2026-12-22, CPU, torch 2.13): at m = 1 the
# default 'all' must train exactly as before, and 'first' must at m = 2. Bitwise equal on the machine
# they were captured on; rel 1e-6 leaves room for another CPU's float kernels.
BEFORE = {
    "m1_det": [0.07938663475215435, 0.07348802592605352, 0.06989869680255652],
    "m1_stoch": [1.5697514176368714, 1.4655573844909668, 1.3306592881679535],
    "m2_det_first": [0.161958434432745, 0.14881774298846723, 0.1319702509790659],
}


def _before_cfg(name: str, **kw) -> TrainConfig:
    common = dict(updates=30, checkpoint_every=30)
    return {"m1_det": lambda: tiny(dt=0.01, input_noise=0.05, horizon=3, **common, **kw),
            "m1_stoch": lambda: tiny(model_type="stoch", dt=0.01, horizon=2, input_noise=0.01, nll_beta=0.5,
                                     **common, **kw),
            "m2_det_first": lambda: tiny(dt=0.02, input_noise=0.05, horizon=3, window_offsets="first", **common,
                                         **kw)}[name]()


@pytest.mark.parametrize("name", list(BEFORE))
def test_training_is_as_before_where_the_windows_are(data_dir, tmp_path, name):
    ds = Dataset.load(data_dir)
    _, info = T.train(_before_cfg(name), ds, tmp_path / "m.pt", progress=False)
    assert [r["loss"] for r in info["history"]] == pytest.approx(BEFORE[name], rel=1e-6, abs=0)
    if name.startswith("m1"):  # at m = 1 'all' and 'first' are the same training, bit for bit
        first, info_f = T.train(_before_cfg(name, window_offsets="first"), ds, tmp_path / "f.pt", progress=False)
        assert info_f["history"] == info["history"]
        assert info_f["dataset"]["fingerprint"] == info["dataset"]["fingerprint"]
        assert info_f["train"] == info["train"] and "window_offsets" not in info["train"]
        loaded = C.load_checkpoint(tmp_path / "m.pt")[0]
        for (k, a), b in zip(first.state_dict().items(), loaded.state_dict().values()):
            assert torch.equal(a, b), k


def test_windows_start_at_every_base_step_at_m_2(data_dir, tmp_path, monkeypatch):
    """dt = 0.02 s on 0.01 s data: the trainer draws starts at odd base steps too, over all 100 - 2 H + 1
    of them, gathers every second row, and normalises over every offset."""
    ds = Dataset.load(data_dir)
    seen = []
    real = T.sample_windows

    def spy(n_ep, n_steps, h, e, b, generator=None, *, stride=1):
        seen.append((n_ep, n_steps, h, stride))
        out = real(n_ep, n_steps, h, e, b, generator, stride=stride)
        seen.append(out[1])
        return out

    monkeypatch.setattr(T, "sample_windows", spy)
    _, info = T.train(tiny(updates=20, checkpoint_every=20, batch_size=64), ds, tmp_path / "m.pt", progress=False)
    n_train = ds.split("train").n_episodes
    assert seen[0] == (n_train, 100, 3, 2)  # K = 100 base steps, windows of H = 3 model steps of 2 rows
    starts = torch.cat([t.flatten() for t in seen[1::2]])
    assert int(starts.min()) >= 0 and int(starts.max()) <= 100 - 3 * 2 and bool((starts % 2 == 1).any())
    assert info["train"]["window_offsets"] == "all" and info["dataset"]["steps_per_episode"] == 50
    st_all, st_first = ds.stats(0.02, offsets="all"), ds.stats(0.02, offsets="first")
    np.testing.assert_array_equal(info["normalization"]["obs_std"], np.maximum(st_all.obs_std, metrics.STD_FLOOR))
    assert not np.array_equal(st_all.obs_std, st_first.obs_std)


def test_a_checkpoint_of_first_offsets_is_not_continued_with_all(data_dir, tmp_path, capsys):
    """A checkpoint written before the option (offset 0 only, no window_offsets in its settings) resumes
    under --window-offsets first and is refused under the default: the settings differ, and so does the
    dataset fingerprint (the windows are made differently)."""
    ds = Dataset.load(data_dir)
    first = tiny(updates=20, checkpoint_every=10, window_offsets="first")
    T.train(first, ds, tmp_path / "m.pt", progress=False, stop_after=10)
    with pytest.raises(ValueError, match="window_offsets: checkpoint None, this command 'all'"):
        T.train(first.replace(window_offsets="all"), ds, tmp_path / "m.pt", progress=False)
    assert T.train(first, ds, tmp_path / "m.pt", progress=False)[1]["updates_done"] == 20
    _, every = T.train(tiny(updates=10, checkpoint_every=10), ds, tmp_path / "a.pt", progress=False)
    assert every["dataset"]["fingerprint"] != C.load_checkpoint(tmp_path / "m.pt")[1]["dataset"]["fingerprint"]
    assert T.main([*_cli(data_dir, tmp_path, "--window-offsets", "first"), "--out", str(tmp_path / "c.pt")]) == 0
    assert "window_offsets" not in C.load_checkpoint(tmp_path / "c.pt")[1]["train"]


def test_the_trainers_old_names_still_import():
    from warpmb.train import DEFAULT_UPDATES, TrainConfig as TC, TrainingDiverged, load_checkpoint, paper_train_config as p
    assert TC is TrainConfig and p is paper_train_config and load_checkpoint is C.load_checkpoint
    assert DEFAULT_UPDATES == 100_000 and issubclass(TrainingDiverged, RuntimeError)
    assert T.multistep_loss is L.multistep_loss and T.list_snapshots is C.list_snapshots


# ------------------------------------------------------------------------------------- divergence


def test_nan_loss_stops_with_the_update_and_keeps_the_last_good_checkpoint(data_dir, tmp_path, monkeypatch):
    ds = Dataset.load(data_dir)
    real, calls = T.multistep_loss, [0]

    def poisoned(*a, **kw):
        calls[0] += 1
        out = real(*a, **kw)
        return out * float("nan") if calls[0] >= 75 else out

    monkeypatch.setattr(T, "multistep_loss", poisoned)
    with pytest.raises(T.TrainingDiverged, match=r"non-finite loss at update 75 .*\(update 60\) is kept"):
        T.train(tiny(updates=100), ds, tmp_path / "m.pt", progress=False)
    model, info = C.load_checkpoint(tmp_path / "m.pt")
    assert info["updates_done"] == 60 and all(torch.isfinite(p).all() for p in model.parameters())
    assert json.loads(C.losses_path(tmp_path / "m.pt").read_text())["updates_done"] == 60
    monkeypatch.setattr(T, "multistep_loss", real)  # the same command continues from the good checkpoint
    assert T.train(tiny(updates=100), ds, tmp_path / "m.pt", progress=False)[1]["updates_done"] == 100


def test_cli_divergence_exits_1_with_the_message(data_dir, tmp_path, capsys):
    argv = _cli(data_dir, tmp_path, "--lr", "1e30")
    assert T.main(argv) == 1
    err = capsys.readouterr().err
    assert "training stopped: non-finite loss at update" in err and "no checkpoint was written" in err
    assert not (tmp_path / "m.pt").exists()


# -------------------------------------------------------------------------------------------- CLI


def test_cli_smoke_in_a_subprocess(data_dir, tmp_path):
    argv = _cli(data_dir, tmp_path, "--standardize")
    r = subprocess.run([sys.executable, "-m", "warpmb.train", *argv], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["updates_done"] == 40 and math.isfinite(summary["final_loss"]) and summary["device"] == "cpu"
    info = C.load_checkpoint(tmp_path / "m.pt")[1]
    assert info["train"]["standardize"] and info["train"]["horizon"] == 2
    assert C.losses_path(tmp_path / "m.pt").exists()


def test_cli_defaults_come_from_the_paper_table():
    m = paper_train_config("walker-walk", "det").model
    assert (m.dt, m.hidden_layers, m.hidden_units, m.activation, m.learning_rate, m.batch_size,
            m.multistep_horizon, m.ensemble_size, m.input_noise) == (0.01, 3, 256, "swish", 5e-4, 512, 5, 5, 0.0)
    s = paper_train_config("ball_in_cup-catch", "stoch")
    assert (s.head, s.dt, s.horizon, s.model.input_noise, s.model.batch_size) == ("gaussian", 0.04, 1, 5e-2, 128)
    assert s.window_offsets == "all"


@pytest.mark.parametrize("extra,message", [
    (["--task", "cartpole-balance"], "unknown task 'cartpole-balance'; known tasks: cartpole-swingup"),
    (["--task", "walker-walk"], "holds task 'cartpole-swingup', not 'walker-walk'"),
    (["--dt", "0.015"], "--dt 0.015 s is not a multiple of the dataset's base step 0.01 s; allowed: 0.01, 0.02"),
    (["--horizon", "0"], "--horizon 0 is not allowed; it must be an integer >= 1"),
    (["--ensemble", "0"], "--ensemble 0 is not allowed; it must be an integer >= 1"),
    (["--noise", "-0.1"], "--noise -0.1 is not allowed; it must be a finite number >= 0"),
    (["--model", "bayes"], "--model 'bayes' is not known; allowed: det, stoch"),
    (["--levels", "3"], "--levels [3] not in the dataset; it has levels [0]"),
    (["--model", "stoch", "--standardize"], "--standardize applies to --model det only"),
    (["--nll-beta", "0.5"], "--nll-beta 0.5 applies to --model stoch only"),
    (["--model", "stoch", "--nll-beta", "1.5"], "--nll-beta 1.5 is not allowed; it must be a number in [0, 1]"),
    (["--horizon", "51"], "--horizon 51 needs episodes of >= 51 steps of 0.02 s; the dataset's have 50"),
    (["--device", "tpu"], "--device 'tpu' is not valid"),
    (["--cuda-graph"], "--cuda-graph needs CUDA; this run is on cpu"),
    (["--window-offsets", "some"], "argument --window-offsets: invalid choice: 'some'"),
    (["--std-param", "log-std"], "--std-param log-std applies to --model stoch only"),
    (["--model", "stoch", "--std-param", "var"], "argument --std-param: invalid choice: 'var'"),
])
def test_cli_bad_input_exits_2_naming_the_value(data_dir, tmp_path, capsys, extra, message):
    argv = _cli(data_dir, tmp_path, *extra)
    with pytest.raises(SystemExit) as e:
        T.main(argv)
    assert e.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "m.pt").exists()


def test_cli_refuses_a_missing_or_corrupt_dataset(tmp_path, capsys):
    synthetic_dataset(tmp_path / "data")
    level = tmp_path / "data" / "level_0.npz"
    level.write_bytes(level.read_bytes()[:200])
    for data in (tmp_path / "data", tmp_path / "nowhere"):
        argv = _cli(data, tmp_path)
        with pytest.raises(SystemExit) as e:
            T.main(argv)
        assert e.value.code == 2
    err = capsys.readouterr().err
    assert "corrupt or truncated" in err and "is not a warpmb dataset" in err


def test_undone_updates_leave_no_trace():
    """What train --cuda-graph relies on to capture (tests/test_gpu.py runs the graphs themselves): updates
    inside undone_updates are undone in place, for an optimizer with state and for a fresh one."""
    import copy
    torch.manual_seed(0)
    model = EnsembleMLP(5, 1, ensemble_size=2, hidden_layers=2, hidden_units=8, activation="swish",
                        head="deterministic", dt=0.02)
    x, u, y = torch.randn(2, 16, 5), torch.randn(2, 16, 1), torch.randn(2, 16, 5)

    def update(m, opt):
        opt.zero_grad(set_to_none=True)
        (m(x, u)[0] - y).square().mean().backward()
        opt.step()

    fresh_model = copy.deepcopy(model)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    with L.undone_updates(model, opt):
        for _ in range(3):
            update(model, opt)
    update(model, opt)  # must equal the first update of a fresh model and optimizer
    fresh_opt = torch.optim.Adam(fresh_model.parameters(), lr=1e-2)
    update(fresh_model, fresh_opt)
    for a, b in zip(model.parameters(), fresh_model.parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    before = [p.detach().clone() for p in model.parameters()]
    moments = [opt.state[p]["exp_avg"].clone() for p in model.parameters()]
    ids = [id(p) for p in model.parameters()]
    with L.undone_updates(model, opt):
        update(model, opt)
        assert any(not torch.equal(p, q) for p, q in zip(model.parameters(), before))
    assert [id(p) for p in model.parameters()] == ids
    for p, q, m in zip(model.parameters(), before, moments):
        assert torch.equal(p, q) and torch.equal(opt.state[p]["exp_avg"], m)
    assert all(int(opt.state[p]["step"]) == 1 for p in model.parameters())
