"""``mapfeat demo``: the whole flow on a simulated town, from drives to the paper's tables.

Stages (one progress line each on stderr): simulate → graph → ingest → match → extract →
train the five ``pipelines/model*.toml`` configs at demo size → evaluate and compare
them (``report/report.md``). ``--quick`` is a small run for the test suite.

Layout of ``OUT``: ``sim/`` (simulator output), ``graph/``, ``store/``,
``runs/<config name>/`` and ``report/``. A re-run over the same ``OUT`` starts afresh;
``OUT`` must be absent, empty, or an earlier demo folder (marked by
``OUT/.mapfeat-output.json`` and holding nothing else), else the demo refuses to start.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from mapfeat._outdir import claim_output_dir
from mapfeat.errors import ConfigError, MapfeatError

__all__ = [
    "HELP",
    "DemoSize",
    "DEMO_SIZE",
    "QUICK_SIZE",
    "add_arguments",
    "run",
    "run_demo",
    "pipeline_configs",
]

HELP = "run the whole flow on a simulated town: simulate, graph, ingest, match, extract, train, evaluate"


@dataclass(frozen=True)
class DemoSize:
    """How big the demo is.

    Attributes
    ----------
    drives
        Simulated drives (the train/val/test split is by drive).
    minutes
        Simulated minutes per drive.
    image_width, image_height
        Camera frame size of the simulator.
    train_overrides
        Overrides applied over every ``pipelines/model*.toml``.
    """

    drives: int
    minutes: float
    image_width: int
    image_height: int
    train_overrides: tuple[tuple[str, object], ...]


# ~40 simulated minutes in all. On top of the trainer's DEMO_OVERRIDES: a 10x larger
# learning rate and 400 steps over all drivelets. With the paper's 1e-4 and 150 steps the
# demo models stay at the constant predictor (A_s and A_v equal those of predicting the
# training mean; see benchmarks/results/notes.md), and no comparison means anything.
DEMO_SIZE = DemoSize(
    drives=8,
    minutes=5.0,
    image_width=64,
    image_height=32,
    train_overrides=(
        ("trainer.lr", 1e-3),
        ("trainer.max_steps_per_epoch", 400),
        ("data.max_drivelets", 0),
    ),
)
# a few simulated minutes, small frames, a handful of optimisation steps.
QUICK_SIZE = DemoSize(drives=5, minutes=0.6, image_width=64, image_height=32, train_overrides=())
# what a demo writes into OUT: only these (and its marker) are cleared by a re-run
_DEMO_ENTRIES = ("sim", "graph", "store", "runs", "report", "view")


class _Stages:
    """Numbered progress lines on stderr."""

    def __init__(self, total: int) -> None:
        self.total, self.i, self.t0 = total, 0, time.perf_counter()

    def run(self, name: str, func, *args, **kwargs):
        self.i += 1
        t = time.perf_counter()
        print(f"mapfeat demo: [{self.i}/{self.total}] {name} ...", file=sys.stderr, flush=True)
        out = func(*args, **kwargs)
        print(
            f"mapfeat demo: [{self.i}/{self.total}] {name} done in {time.perf_counter() - t:.1f} s",
            file=sys.stderr,
            flush=True,
        )
        return out


def pipeline_configs() -> list[Path]:
    """The five Table-1 configs bundled with the package (``mapfeat/pipelines/model*.toml``).

    The repository's top-level ``pipelines/`` holds the same files for users to copy and
    edit; a test keeps the two identical.

    Returns
    -------
    list of pathlib.Path
        The config files, in model order.
    """
    found = sorted((Path(__file__).resolve().parent / "pipelines").glob("model*.toml"))
    if not found:
        raise ConfigError(f"no model*.toml in {Path(__file__).resolve().parent / 'pipelines'}")
    return found


def _cli(argv: list[str]) -> None:
    from mapfeat.cli import main

    rc = main(argv)
    if rc != 0:
        raise MapfeatError(
            f"stage `mapfeat {' '.join(argv[:1])}` failed (exit {rc}); see its message above"
        )


def run_demo(out: str | Path = "mapfeat-demo", quick: bool = False) -> Path:
    """Run the whole flow and return the report folder.

    Parameters
    ----------
    out
        Working folder: absent, empty, or an earlier demo's (then cleared); any other
        folder, the current folder and the home folder are refused.
    quick
        The small size (for tests, under two minutes).

    Returns
    -------
    pathlib.Path
        The report folder (``OUT/report``) holding ``report.md``.
    """
    from mapfeat.evaluate import evaluate
    from mapfeat.simulate import SimConfig, simulate
    from mapfeat.train import config as tc
    from mapfeat.train import load_config, train

    size = QUICK_SIZE if quick else DEMO_SIZE
    overrides = dict(tc.QUICK_OVERRIDES if quick else tc.DEMO_OVERRIDES)
    overrides.update(dict(size.train_overrides))
    overrides["trainer.device"] = "cpu"
    # One torch thread, always: the automatic choice follows the machine's load, and a
    # different thread count gives different float sums, so the demo's tables would
    # change from run to run on the same code and seed.
    overrides["trainer.threads"] = 1
    configs = pipeline_configs()
    out = Path(out)
    # before any work: refuses the cwd, home, / and any folder not provably an earlier demo
    claim_output_dir(out, "demo", entries=_DEMO_ENTRIES, what="mapfeat demo folder")
    sim, graph, store, runs, report = (out / n for n in ("sim", "graph", "store", "runs", "report"))
    st = _Stages(7 + len(configs))
    st.run(
        f"simulate {size.drives} drives x {size.minutes:g} min",
        simulate,
        sim,
        SimConfig(
            seed=0,
            minutes=size.minutes,
            drives=size.drives,
            image_width=size.image_width,
            image_height=size.image_height,
            truth_features=False,
            progress=False,
        ),
    )
    st.run("graph", _cli, ["graph", "--osm", str(sim / "town.osm"), "--out", str(graph)])
    st.run("ingest", _cli, ["ingest", "--src", str(sim), "--store", str(store)])
    st.run("match", _cli, ["match", "--graph", str(graph), "--store", str(store)])
    st.run("extract", _cli, ["extract", "--graph", str(graph), "--store", str(store)])
    run_dirs = []
    for path in configs:
        cfg = load_config(path, overrides)
        d = runs / path.stem
        st.run(f"train {path.stem}", train, store, cfg, d, graph=graph, progress=False)
        run_dirs.append(d)
    st.run(
        "evaluate and compare",
        evaluate,
        store,
        run_dirs[0],
        report,
        compare=tuple(run_dirs[1:]),
        pid_reference=run_dirs[-1],
        truth=sim,  # the simulator's noise-free commands: the human's comfort without sensor noise
    )
    # the viewer: one page per held-out test drive, and the store index
    test_ids = json.loads((run_dirs[0] / "split.json").read_text())["test"]
    view = ["view", "--store", str(store), "--graph", str(graph), "--out", str(out / "view")]
    st.run("view", _cli, view + (["--drive", *test_ids] if test_ids else []))
    print(
        f"mapfeat demo: done in {time.perf_counter() - st.t0:.0f} s; report: {report / 'report.md'}"
        f"; viewer: {out / 'view' / 'index.html'}",
        file=sys.stderr,
    )
    return report


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out",
        default="mapfeat-demo",
        help="working folder (default ./mapfeat-demo): absent, empty, or an earlier demo's",
    )
    parser.add_argument("--quick", action="store_true", help="a small run (under two minutes)")


def run(args: argparse.Namespace) -> int:
    report = run_demo(args.out, quick=args.quick)
    print(report / "report.md")
    print(Path(args.out) / "view" / "index.html")
    return 0
