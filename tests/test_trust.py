"""Results you can trust (issue 41), on the CPU: a resume never mixes two runs' settings, a bad input is exit
code 2 naming it, a damaged file of a resumable folder is moved aside and made again, files are readable by
others (the umask applies), wall times add up over resumed runs, and the CLI's own messages and streams."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from warpmb import bench, collect, evaluate, storage, train
from warpmb.config import paper_train_config
from warpmb.data import Dataset, Episodes
from warpmb.tasks import get_task

EVAL = ["--task", "cartpole-swingup", "--max-steps", "5", "--particles", "8", "--horizon", "0.1", "--device", "cpu",
        "--no-progress"]


def _exit_code(main, argv) -> int:
    with pytest.raises(SystemExit) as e:
        main(argv)
    return e.value.code


def _rewards(out) -> list[float]:
    return [e["normalized_reward"] for e in json.loads((out / "summary.json").read_text())["episodes"]]


def _truncate(path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


# ------------------------------------------------------------------------------------------ evaluate


def test_a_rerun_with_other_envs_is_refused_naming_the_field_and_overwrite_replaces_it(tmp_path, capsys):
    """The issue's recipe: episodes of an --envs 1 run in a folder that an --envs 2 run resumes."""
    a, b, m = tmp_path / "A", tmp_path / "B", tmp_path / "M"
    assert evaluate.main([*EVAL, "--episodes", "3", "--envs", "1", "--out", str(a)]) == 0
    assert evaluate.main([*EVAL, "--episodes", "3", "--envs", "2", "--out", str(b)]) == 0
    assert _rewards(a) != _rewards(b)
    m.mkdir()
    (m / "episode_0.npz").write_bytes((a / "episode_0.npz").read_bytes())
    capsys.readouterr()
    assert _exit_code(evaluate.main, [*EVAL, "--episodes", "3", "--envs", "2", "--out", str(m)]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"{m} holds episodes of another run: envs 1 there, 2 now" in err and "--overwrite" in err
    # a folder with an identity file: any field of it, e.g. a planner setting
    assert _exit_code(evaluate.main, [*EVAL, "--episodes", "3", "--envs", "1", "--out", str(a), "--sigma", "0.3"]) == 2
    assert "planner.sigma 0.5 there, 0.3 now" in capsys.readouterr().err
    assert evaluate.main([*EVAL, "--episodes", "3", "--envs", "2", "--out", str(m), "--overwrite"]) == 0
    assert _rewards(m) == _rewards(b)


def test_more_episodes_resume_as_one_run_would_have_run_them(tmp_path):
    """The batches are fixed by --episodes and --envs: a last batch that grows is run again."""
    one, two = tmp_path / "one", tmp_path / "two"
    assert evaluate.main([*EVAL, "--episodes", "4", "--envs", "2", "--out", str(one)]) == 0
    assert evaluate.main([*EVAL, "--episodes", "3", "--envs", "2", "--out", str(two)]) == 0
    assert evaluate.main([*EVAL, "--episodes", "4", "--envs", "2", "--out", str(two)]) == 0
    assert _rewards(two) == _rewards(one)


def test_a_damaged_episode_is_moved_aside_and_run_again(tmp_path, capsys):
    out = tmp_path / "ev"
    argv = [*EVAL, "--episodes", "2", "--envs", "1", "--out", str(out)]
    assert evaluate.main(argv) == 0
    before = _rewards(out)
    _truncate(out / "episode_1.npz")
    capsys.readouterr()
    assert evaluate.main(argv) == 0
    err = capsys.readouterr().err
    assert f"{out / 'episode_1.npz'} is damaged" in err and "episode_1.npz.damaged" in err
    assert (out / "episode_1.npz.damaged").exists() and _rewards(out) == before


def test_wall_time_sums_over_resumed_runs(tmp_path, monkeypatch):
    out = tmp_path / "ev"
    argv = [*EVAL, "--episodes", "2", "--envs", "1", "--out", str(out)]
    assert evaluate.main(argv) == 0
    first = json.loads((out / "summary.json").read_text())
    assert len(first["wall_time_runs_s"]) == 1 and first["wall_time_s"] == pytest.approx(first["wall_time_runs_s"][0])
    (out / "episode_1.npz").unlink()  # as if killed before the last batch was written
    monkeypatch.setattr(storage, "RUN_ID", "a-second-run")
    assert evaluate.main(argv) == 0
    s = json.loads((out / "summary.json").read_text())
    runs = s["wall_time_runs_s"]
    assert len(runs) == 2 and s["wall_time_s"] == pytest.approx(sum(runs)) and all(t > 0 for t in runs)


def test_max_steps_beyond_the_episode_and_too_few_particles(tmp_path, capsys):
    assert _exit_code(evaluate.main, [*EVAL, "--max-steps", "1001", "--out", str(tmp_path)]) == 2
    assert "--max-steps 1001 is longer than cartpole-swingup's episode of 1000 control steps" in capsys.readouterr().err
    with pytest.raises(ValueError, match=r"--max-steps 1001 must be in \[1, 1000\]"):
        evaluate.evaluate(get_task("cartpole-swingup"), evaluate.paper_planner("cartpole"), episodes=1, n_envs=1,
                          seed=0, max_steps=1001, device=torch.device("cpu"), model=evaluate.ModelChoice("mujoco-c"),
                          out=tmp_path)
    # one particle: the elites follow (and the run says so); --elites sets them, within the particles
    out = tmp_path / "one"
    assert evaluate.main([*EVAL, "--particles", "1", "--episodes", "1", "--max-steps", "2", "--out", str(out)]) == 0
    assert "--particles 1: 1 elites" in capsys.readouterr().err
    assert json.loads((out / "summary.json").read_text())["planner"]["n_elites"] == 1
    assert _exit_code(evaluate.main, [*EVAL, "--particles", "4", "--elites", "5", "--out", str(tmp_path)]) == 2
    assert "--elites 5 must be at most the particles (4)" in capsys.readouterr().err


def _synthetic_dataset(path, task_name: str, n: int = 4, k: int = 40) -> None:
    task = get_task(task_name)
    rng = np.random.default_rng(0)
    f = np.float32
    ep = Episodes(rng.normal(size=(n, k + 1, task.obs_dim)).astype(f), rng.uniform(-1, 1, (n, k, task.act_dim)).astype(f),
                  np.zeros((n, k), f), np.zeros((n, k + 1, 2)), np.zeros((n, k + 1, 2)))
    Dataset(task_name, task.base_dt, {0: ep}, {}).save(path)


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """Tiny checkpoints of cartpole-swingup and finger-spin, trained on synthetic data."""
    root = tmp_path_factory.mktemp("ckpt")
    out = {}
    for name in ("cartpole-swingup", "finger-spin"):
        data = root / f"{name}-data"
        _synthetic_dataset(data, name)
        cfg = paper_train_config(name, "det", hidden_layers=2, hidden_units=8, ensemble_size=1, horizon=2, updates=5,
                                 batch_size=8, log_every=5, checkpoint_every=5)
        train.train(cfg, Dataset.load(data), root / f"{name}.pt", progress=False, dataset_path=str(data))
        out[name] = (root / f"{name}.pt", data)
    return out


def test_bad_models_and_datasets_are_exit_2_naming_the_file(checkpoints, tmp_path, capsys):
    ckpt, data = checkpoints["cartpole-swingup"]
    finger, finger_data = checkpoints["finger-spin"]
    base = [*EVAL, "--episodes", "1", "--out", str(tmp_path / "ev")]

    def refused(extra, message):
        assert _exit_code(evaluate.main, [*base, *extra]) == 2
        err = capsys.readouterr().err
        assert message in err, err
        assert not (tmp_path / "ev" / "episode_0.npz").exists()  # refused before any episode ran

    refused(["--model", str(finger)], f"--model {finger} was trained for 'finger-spin', not --task cartpole-swingup")
    (tmp_path / "empty").mkdir()
    refused(["--model", str(ckpt), "--data", str(tmp_path / "empty")], "meta.json is missing")
    refused(["--model", str(ckpt), "--data", str(finger_data)], "holds task 'finger-spin', not 'cartpole-swingup'")
    cut = tmp_path / "cut"
    _synthetic_dataset(cut, "cartpole-swingup")
    _truncate(cut / "level_0.npz")
    refused(["--model", str(ckpt), "--data", str(cut)], f"{cut / 'level_0.npz'} is corrupt or truncated")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(ckpt.read_bytes()[:300])
    refused(["--model", str(bad)], f"{bad} is not a readable warpmb checkpoint")


# ------------------------------------------------------------------------------------------ train


def test_train_moves_a_damaged_checkpoint_aside_refuses_other_settings_and_sums_its_runs(tmp_path, capsys):
    data, out = tmp_path / "data", tmp_path / "m.pt"
    _synthetic_dataset(data, "cartpole-swingup")
    argv = ["--task", "cartpole-swingup", "--data", str(data), "--out", str(out), "--device", "cpu", "--hidden-units",
            "8", "--hidden-layers", "2", "--ensemble", "1", "--horizon", "2", "--updates", "10", "--batch-size", "8",
            "--log-every", "5", "--checkpoint-every", "5", "--no-progress"]
    cfg = paper_train_config("cartpole-swingup", "det", hidden_layers=2, hidden_units=8, ensemble_size=1, horizon=2,
                             updates=10, batch_size=8, log_every=5, checkpoint_every=5)
    train.train(cfg, Dataset.load(data), out, progress=False, stop_after=5)  # as if killed half-way
    assert train.main(argv) == 0
    ck = torch.load(out, weights_only=True)
    assert len(ck["train_time_runs_s"]) == 2 and ck["train_time_s"] == pytest.approx(sum(ck["train_time_runs_s"]))
    final = {k: v.clone() for k, v in ck["state_dict"].items()}
    _truncate(out)
    capsys.readouterr()
    assert train.main(argv) == 0
    assert f"{out} is damaged" in capsys.readouterr().err and (tmp_path / "m.pt.damaged").exists()
    for k, v in torch.load(out, weights_only=True)["state_dict"].items():  # trained again, to the same weights
        torch.testing.assert_close(v, final[k], rtol=0, atol=0)
    assert _exit_code(train.main, [*argv, "--lr", "0.01"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"{out} was trained with other settings (learning_rate: checkpoint" in err and "--overwrite" in err
    assert train.main([*argv, "--lr", "0.01", "--overwrite"]) == 0


# ------------------------------------------------------------------------------------------ collect

COLLECT = ["--task", "cartpole-swingup", "--source", "mpc", "--episodes", "2", "--levels", "0", "--max-steps", "5",
           "--envs", "1", "--device", "cpu", "--no-progress"]


def test_collect_moves_a_truncated_level_aside_and_collects_it_again(tmp_path, capsys):
    out = tmp_path / "ds"
    assert collect.main([*COLLECT, "--out", str(out)]) == 0
    level = out / "level_0.npz"
    with np.load(level) as z:
        obs = z["obs"]
        meta = json.loads(str(z["meta"]))
    assert meta["wall_time_s"] == pytest.approx(sum(meta["wall_time_runs_s"])) and meta["n_envs"] == 1
    _truncate(level)
    capsys.readouterr()
    assert collect.main([*COLLECT, "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert f"{level} is damaged" in err and (out / "level_0.npz.damaged").exists()
    with np.load(level) as z:
        np.testing.assert_array_equal(z["obs"], obs)


def test_collect_redoes_a_damaged_part_and_sums_the_runs(tmp_path, capsys, monkeypatch):
    out, ref = tmp_path / "ds", tmp_path / "ref"
    assert collect.main([*COLLECT, "--out", str(ref)]) == 0
    real, calls = collect.collect_batch, []

    def dies_on_the_second(*args, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # as if killed after the first batch
        return real(*args, **kw)
    monkeypatch.setattr(collect, "collect_batch", dies_on_the_second)
    with pytest.raises(KeyboardInterrupt):
        collect.main([*COLLECT, "--out", str(out)])
    monkeypatch.setattr(collect, "collect_batch", real)
    parts = out / ".parts" / "level_0"
    assert sorted(p.name for p in parts.iterdir() if p.suffix == ".npz") == ["part_0.npz"]
    monkeypatch.setattr(storage, "RUN_ID", "a-second-run")
    assert collect.main([*COLLECT, "--out", str(out)]) == 0  # resumes after part 0
    with np.load(out / "level_0.npz") as z, np.load(ref / "level_0.npz") as r:
        np.testing.assert_array_equal(z["obs"], r["obs"])
        assert len(json.loads(str(z["meta"]))["wall_time_runs_s"]) == 2
    # a damaged part: moved aside, collected again
    (out / "level_0.npz").unlink()
    parts.mkdir(parents=True)
    (parts / "part_0.npz").write_bytes(b"PK\x03\x04 not a zip")
    capsys.readouterr()
    assert collect.main([*COLLECT, "--out", str(out)]) == 0
    assert "part_0.npz is damaged" in capsys.readouterr().err
    with np.load(out / "level_0.npz") as z, np.load(ref / "level_0.npz") as r:
        np.testing.assert_array_equal(z["obs"], r["obs"])


# ------------------------------------------------------------------------------------------ files, streams


@pytest.mark.parametrize("umask,mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_files_get_the_mode_open_would_give_them(tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        storage.write_json(tmp_path / "a.json", {"x": 1})
        storage.save_npz(tmp_path / "b.npz", x=np.zeros(2))
        storage.save_torch(tmp_path / "c.pt", {"x": torch.zeros(2)})
        storage.write_text(tmp_path / "d.md", "x")
    finally:
        os.umask(old)
    for name in ("a.json", "b.npz", "c.pt", "d.md"):
        assert (tmp_path / name).stat().st_mode & 0o777 == mode, name


def test_an_evaluation_folder_is_readable_by_others_under_umask_022(tmp_path):
    old = os.umask(0o022)
    try:
        assert evaluate.main([*EVAL, "--episodes", "1", "--max-steps", "2", "--out", str(tmp_path / "ev")]) == 0
    finally:
        os.umask(old)
    files = sorted((tmp_path / "ev").iterdir())
    assert {f.name for f in files} == {"episode_0.npz", "summary.json", "identity.json"}
    assert all(f.stat().st_mode & 0o777 == 0o644 for f in files)


def test_a_damaged_file_is_moved_aside_beside_an_earlier_one(tmp_path, capsys):
    f = tmp_path / "x.json"
    for n in range(2):
        f.write_text("{ truncated")
        assert storage.read_or_set_aside(f, lambda p: json.loads(p.read_text())) is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.json.damaged", "x.json.damaged.1"]
    assert capsys.readouterr().err.count(f"warpmb: warning: {f} is damaged (JSONDecodeError") == 2
    assert storage.read_or_set_aside(tmp_path / "missing.json", json.loads) is None


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the machine without a GPU")
def test_no_cuda_driver_warning_without_a_gpu():
    r = subprocess.run([sys.executable, "-c", "from warpmb.kernels import init_warp; init_warp(); import warp; "
                        "print(warp.get_device('cpu'))"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "cpu", r.stderr
    assert "CUDA driver" not in r.stderr, r.stderr


def test_bench_flags_a_share_above_the_peak_and_names_what_it_wrote(tmp_path, capsys):
    assert bench.share_of_peak(0.108e12, 0.05) == "0.108 (above the measured peak 0.05: a measurement error)"
    assert bench.share_of_peak(0.025e12, 0.0503) == "0.025 (49.7%)"
    out = tmp_path / "b"
    # one particle (a traceback before: n_elites=2 > n_particles=1)
    assert bench.main(["--device", "cpu", "--tasks", "cartpole-swingup", "--envs", "1", "--repeats", "1",
                       "--particles", "1", "--impls", "true/mujoco-c", "--out", str(out)]) == 0
    cap = capsys.readouterr()
    assert "--particles 1: 1 elites" in cap.err
    assert cap.err.strip().splitlines()[-1] == f"warpmb bench: wrote {out / 'bench.json'} and {out / 'bench.md'}"
    data = json.loads((out / "bench.json").read_text())
    assert data["records"][0]["n_elites"] == 1 and data["peak_samples"] == bench.PEAK_SAMPLES
    assert f"{data['matmul_peak_tflops']:.3g} TFLOP/s" in cap.out and "\r" not in cap.out + cap.err


def test_progress_bars_stay_off_where_stderr_is_not_a_terminal(capsys):
    from warpmb.progress import progress_bar
    assert list(progress_bar(range(3), desc="x")) == [0, 1, 2]
    assert capsys.readouterr().err == ""  # (pytest's captured stderr is no terminal)


# ------------------------------------------------------------------------------------------ usage errors


def _usage_cases(tmp):
    from warpmb import ablate
    from warpmb.diagnose import __main__ as diagnose
    file = tmp / "a-file"
    file.write_bytes(b"not a checkpoint")
    cut = tmp / "episode_0.npz"
    cut.write_bytes(b"PK\x03\x04")
    return [
        (collect.main, ["--task", "cartpole-swingup", "--out", str(file), "--device", "cpu"], f"--out {file}: {file} is a file"),
        (collect.main, ["--task", "cartpole-swingup", "--out", str(tmp / "c"), "--seed", "-1", "--device", "cpu"],
         "--seed -1 is not allowed; it must be >= 0"),
        (evaluate.main, [*EVAL, "--out", str(file / "x")], f"--out {file / 'x'}: {file} is a file, not a folder"),
        (bench.main, ["--device", "cpu", "--out", str(file)], f"--out {file}: {file} is a file"),
        (train.main, ["--task", "cartpole-swingup", "--data", str(tmp), "--out", str(tmp), "--device", "cpu"],
         f"--out {tmp} is a folder; give the checkpoint's file name"),
        (ablate.main, ["det-vs-stoch", "--scale", "smoke", "--device", "cpu", "--out", str(file)], "is a file"),
        (diagnose.main, ["mse_by_dim", str(file), "--data", str(tmp)], f"checkpoint: {file} is not a readable warpmb"),
        (diagnose.main, ["plan_disagreement", str(file), str(cut)], f"episode {cut} is damaged or not of its kind"),
    ]


@pytest.mark.parametrize("case", range(8))
def test_usage_errors_of_every_command_are_exit_2_with_one_line(tmp_path, capsys, case):
    main, argv, message = _usage_cases(tmp_path)[case]
    assert _exit_code(main, argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert message in err[-1] and "Traceback" not in "\n".join(err), err
