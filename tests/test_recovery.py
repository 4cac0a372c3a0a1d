"""Recovery and one-line errors: a ``train`` run killed before its first checkpoint can be
restarted or resumed; bad queries, output paths, checkpoints and ``norm.json`` files give
one line on stderr and a non-zero exit, never a traceback.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from mapfeat.cli import main
from mapfeat.train.config import dump_config

pytestmark = pytest.mark.timeout(600)


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """One torch thread on a shared machine (OpenMP spin-waiting); restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _one_line_error(capsys, verb: str) -> str:
    """The error line: the last on stderr, the only one, after progress lines, no traceback."""
    err = capsys.readouterr().err.strip()
    errors = [ln for ln in err.splitlines() if ": error: " in ln]
    assert len(errors) == 1 and "Traceback" not in err, err
    assert errors[0].startswith(f"mapfeat {verb}: error: ") and err.endswith(errors[0]), err
    return errors[0]


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    from test_train import make_store

    root = tmp_path_factory.mktemp("recovery_store")
    make_store(root, n_drives=5, steps=120, frames=False)
    return root


@pytest.fixture(scope="module")
def config_file(tmp_path_factory) -> Path:
    from test_train import small_config

    cfg = small_config(
        **{
            "model.camera": False,
            "model.route_map": False,
            "trainer.max_steps_per_epoch": 2,
            "trainer.batch_size": 4,
            "trainer.threads": 1,
        }
    )
    path = tmp_path_factory.mktemp("recovery_cfg") / "c.toml"
    dump_config(cfg, path)
    return path


@pytest.fixture(scope="module")
def trained_run(store, config_file, tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("recovery_run") / "run"
    assert main(["train", "--store", str(store), "--config", str(config_file),
                 "--out", str(run), "--quiet"]) == 0  # fmt: skip
    return run


# ------------------------------------------------------------------ train recovery

# Runs `mapfeat train` with the first optimisation step replaced by a SIGKILL of the
# process: the state a run is left in when killed (OOM, pre-emption) before its first
# checkpoint. Nothing of the trainer's own clean-up can run.
_KILLED_TRAIN = textwrap.dedent(
    """
    import os, signal, sys
    import mapfeat.train.trainer as T
    T.train_step = lambda *a, **k: os.kill(os.getpid(), signal.SIGKILL)
    from mapfeat.cli import main
    main(sys.argv[1:])
    """
)


def _killed_run(store: Path, config: Path, out: Path) -> None:
    argv = ["train", "--store", str(store), "--config", str(config), "--out", str(out), "--quiet"]
    p = subprocess.run(
        [sys.executable, "-c", _KILLED_TRAIN, *argv], capture_output=True, text=True, timeout=300
    )
    assert p.returncode == -signal.SIGKILL, p.stderr[-2000:]
    assert (out / "config.toml").is_file()  # the run got as far as its folder
    assert not list((out / "checkpoints").glob("*.pt"))


def test_train_killed_before_first_checkpoint_resumes_without_config(
    store, config_file, tmp_path, capsys
):
    run = tmp_path / "run"
    _killed_run(store, config_file, run)
    rc = main(["train", "--store", str(store), "--out", str(run), "--resume", "--quiet"])
    assert rc == 0, capsys.readouterr().err
    assert (run / "checkpoints" / "epoch_001.pt").is_file()
    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert [x["event"] for x in log].count("start") == 1  # started afresh: the old log went


def test_train_killed_before_first_checkpoint_restarts(store, config_file, tmp_path, capsys):
    run = tmp_path / "run"
    _killed_run(store, config_file, run)
    argv = ["train", "--store", str(store), "--config", str(config_file), "--out", str(run)]
    assert main([*argv, "--quiet"]) == 0, capsys.readouterr().err
    assert (run / "checkpoints" / "epoch_001.pt").is_file()
    capsys.readouterr()
    # a finished run is still never overwritten by a plain re-run
    assert main([*argv, "--quiet"]) == 2
    assert "not empty" in _one_line_error(capsys, "train")


def test_partial_run_with_a_user_file_is_not_restarted(store, config_file, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    from mapfeat._outdir import write_marker

    write_marker(run, "train", entries=["config.toml", "checkpoints"])
    (run / "notes.txt").write_text("mine")
    rc = main(["train", "--store", str(store), "--config", str(config_file), "--out", str(run)])
    assert rc == 2 and "'notes.txt'" in _one_line_error(capsys, "train")
    assert sorted(os.listdir(run)) == [".mapfeat-output.json", "notes.txt"]
    # --resume without a config on a folder with neither checkpoint nor config.toml
    (run / "notes.txt").unlink()
    rc = main(["train", "--store", str(store), "--out", str(run), "--resume"])
    assert rc == 2 and "a config is needed" in _one_line_error(capsys, "train")


# ------------------------------------------------------------------ query


def test_query_explain_after_a_comment(store, capsys):
    rc = main(["query", "--store", str(store), "/* c */ EXPLAIN SELECT 1"])
    out = capsys.readouterr().out
    assert rc == 0 and "PROJECTION" in out.upper()
    rc = main(["query", "--store", str(store), "-- why\n/* c */ EXPLAIN /* d */ DELETE FROM gps"])
    assert rc == 2 and "DELETE statements are not allowed" in _one_line_error(capsys, "query")


def test_query_out_naming_a_folder(store, tmp_path, capsys):
    folder = tmp_path / "x.csv"
    folder.mkdir()
    (folder / "keep.txt").write_text("mine")
    rc = main(["query", "--store", str(store), "SELECT 1 AS x", "--out", str(folder)])
    assert rc == 2 and "is a folder" in _one_line_error(capsys, "query")
    assert os.listdir(folder) == ["keep.txt"]
    assert sorted(os.listdir(tmp_path)) == ["x.csv"]


def test_query_out_unwritable(store, tmp_path, capsys):
    if os.path.isdir("/proc/self"):  # not writable even for root
        rc = main(["query", "--store", str(store), "SELECT 1 AS x", "--out", "/proc/q.csv"])
        assert rc == 2 and "cannot write" in _one_line_error(capsys, "query")
    if os.geteuid() != 0:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        try:
            rc = main(["query", "--store", str(store), "SELECT 1 AS x", "--out", str(ro / "q.csv")])
            assert rc == 2 and "cannot write" in _one_line_error(capsys, "query")
            assert os.listdir(ro) == []
        finally:
            ro.chmod(0o700)


# ------------------------------------------------------------------ checkpoints and norm.json


class _Evil:
    """Unpickling this would run a shell command (what a crafted checkpoint does)."""

    def __init__(self, flag: Path) -> None:
        self.flag = flag

    def __reduce__(self):
        return (os.system, (f"touch {self.flag}",))


def _crafted(path: Path, flag: Path) -> None:
    torch.save({"model": _Evil(flag), "global_step": 1}, path)


def _truncated(path: Path, flag: Path) -> None:
    path.write_bytes(path.read_bytes()[:300])


def _not_ours(path: Path, flag: Path) -> None:
    torch.save({"weights": torch.zeros(3)}, path)


def _wrong_shapes(path: Path, flag: Path) -> None:
    state = torch.load(path, weights_only=True)
    state["model"] = {k: torch.zeros(1) for k in state["model"]}
    torch.save(state, path)


@pytest.mark.parametrize(
    "damage, needle",
    [
        (_crafted, "not a readable mapfeat checkpoint"),
        (_truncated, "not a readable mapfeat checkpoint"),
        (_not_ours, "not a mapfeat checkpoint"),
        (_wrong_shapes, "does not fit the run's config.toml"),
    ],
)
def test_evaluate_on_a_bad_checkpoint(store, trained_run, tmp_path, capsys, damage, needle):
    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    flag = tmp_path / "PWNED"
    ckpt = run / "checkpoints" / "epoch_001.pt"
    damage(ckpt, flag)
    rc = main(["evaluate", "--store", str(store), "--run", str(run), "--out", str(tmp_path / "r")])
    line = _one_line_error(capsys, "evaluate")
    assert rc == 2 and needle in line and str(ckpt) in line
    assert "weights_only" not in line  # never advise loading arbitrary pickles
    assert not flag.exists() and not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    "text",
    [
        b"[1, 2]",
        b'{"steering_deg": 1, "speed_kmh": {"mean": 0, "std": 1}}',
        b'{"steering_deg": {"mean": 0, "std": 0}, "speed_kmh": {"mean": 0, "std": 1}}',
        b'{"steering_deg": {"mean": "a", "std": 1}, "speed_kmh": {"mean": 0, "std": 1}}',
        b"\xff\xfe{",
        b'{"steering_deg": ',
    ],
)
def test_evaluate_with_a_malformed_norm_json(store, trained_run, tmp_path, capsys, text):
    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    (run / "norm.json").write_bytes(text)
    rc = main(["evaluate", "--store", str(store), "--run", str(run), "--out", str(tmp_path / "r")])
    line = _one_line_error(capsys, "evaluate")
    assert rc == 2 and "norm.json" in line
    assert not (tmp_path / "r").exists()


def test_resume_from_a_truncated_checkpoint(store, trained_run, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    _truncated(run / "checkpoints" / "epoch_001.pt", tmp_path / "flag")
    rc = main(["train", "--store", str(store), "--out", str(run), "--resume", "--epochs", "2"])
    line = _one_line_error(capsys, "train")
    assert rc == 2 and "epoch_001.pt" in line and "weights_only" not in line
