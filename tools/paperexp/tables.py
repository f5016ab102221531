"""The paper's tables as data: each row is one real run (``semslam-app`` or ``tools/map_offline.py``)
with its exact arguments; rows whose runs have the same arguments share one run folder (the
tracking run is also the 0 % row of the sparsity table and the first of the five trials).

Nothing here runs anything: ``build_tables(dataset, budget)`` returns ``Table`` objects that the
runner executes and the report prints.
"""

from __future__ import annotations

import hashlib
import re
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Literal, Optional, Sequence, Tuple

from semslam.config.runtime import RuntimeConfig
from semslam.mapping.config import MappingConfig

Kind = Literal["app", "offline"]

#: where the paper's numbers quoted here come from (the only ones with a source at hand)
PAPER_SOURCE = (
    "Haghighi, Kumar, Thiran, Van Gool, 'Neural Implicit Dense Semantic SLAM' (2023), Replica; the figures "
    "below are those quoted in semslam's issue #15 (depth sparsity) and design notes (memory). The stored copy of "
    "the paper (ar5iv 2304.14560) gave its abstract only, so no other number of its tables could be looked up: "
    "those cells say 'not found' rather than guess."
)


@dataclass(frozen=True)
class Budget:
    """How long each run trains: ``quick`` (the whole report in about an hour on 2 cores) or ``full``
    (the real budget: the app's defaults, a long offline training)."""

    name: str
    #: frames of the sequence every run reads (None: all)
    max_frames: Optional[int]
    #: ``semslam-app`` options of every app run (after the dataset)
    app_args: Tuple[str, ...]
    #: offline mapper: iterations (the same for every offline row) and a wall-time cap in minutes
    offline_iterations: int
    offline_minutes: float
    #: offline held-out frames: every ``holdout_every``-th frame, every ``eval_every``-th of them scored
    holdout_every: int = 5
    eval_every: int = 1
    #: more ``tools/map_offline.py`` options of every offline run (e.g. a coarser mesh)
    offline_args: Tuple[str, ...] = ()
    #: held-out views each app run scores (``runtime.heldout_max_frames``; None: the app's default)
    app_heldout_frames: Optional[int] = None
    #: the app's tracker (``orbslam3``; ``gt`` replays the reference poses: tests only)
    tracker: str = "orbslam3"
    #: rough minutes per run, for the progress line before any run of the session finished
    guess_minutes: Dict[str, float] = field(default_factory=lambda: {"app": 5.0, "offline": 5.0})


#: 60 frames; about 850 iterations an app run and 500 an offline run: at 150 / 300 the semantic
#: heads had learnt nothing yet (mIoU 0 in every row) and the depth figures were noise. The
#: held-out scoring is what is cut to fit the hour: an app row spent 71 s of its 3.2 min on 7 views,
#: an offline row 2.5 of its 4.8 min on 4 full-resolution frames (2026-12-22, AMD 2-core)
QUICK = Budget(
    "quick", max_frames=60,
    app_args=("--set", "runtime.iterations_per_keyframe=15", "--set", "runtime.final_iterations=450"),
    offline_iterations=500, offline_minutes=20.0, eval_every=6, app_heldout_frames=5,
    # two threads: the runs go one after another, and the held-out march would leave a core idle
    offline_args=("--mesh-voxel", "0.05", "--threads", "2"),
    guess_minutes={"app": 3.0, "offline": 2.5},
)
#: offline held-out scoring: one held-out frame in 10 (6 of room0's 60, spread over the sequence): on the
#: offline mapper's one thread beside an app run, a full-resolution frame took about 2 minutes of the
#: every-pixel march, so all 60 would be two hours a run
FULL = Budget("full", max_frames=None, app_args=(), offline_iterations=4000, offline_minutes=180.0, eval_every=10,
              guess_minutes={"app": 15.0, "offline": 45.0})
BUDGETS = {"quick": QUICK, "full": FULL}


@dataclass(frozen=True)
class Run:
    """One run: ``kind`` (``app``: ``semslam-app``; ``offline``: ``tools/map_offline.py``) and its
    arguments without ``--output``. ``{needs}`` in an argument is the folder of the run ``needs``
    (which runs first). ``views``: the result also renders the input-vs-rendered grid."""

    kind: Kind
    args: Tuple[str, ...]
    needs: Optional["Run"] = None
    views: bool = False
    #: a short name for its folder (``slam``, ``sparsity-0.3``, ``offline-robust``...)
    tag: str = ""

    @property
    def key(self) -> str:
        """The run folder's name: its tag and a hash of its kind and arguments (and of the run it
        needs): the same arguments, the same folder, which is how a finished run is found again."""
        text = " ".join((self.kind,) + self.args) + (f" <{self.needs.key}>" if self.needs else "")
        digest = hashlib.sha1(text.encode()).hexdigest()[:10]
        slug = re.sub(r"[^A-Za-z0-9.]+", "-", self.tag).strip("-") or self.kind
        return f"{slug}-{digest}"

    def folder(self, out_dir: Path) -> Path:
        return Path(out_dir) / "runs" / self.key

    def resolved_args(self, out_dir: Path) -> List[str]:
        need = str(self.needs.folder(out_dir)) if self.needs else None
        out = []
        for a in self.args:
            if "{needs}" in a:
                if need is None:
                    raise ValueError(f"run argument {a!r} names {{needs}} but the run needs none")
                a = a.replace("{needs}", need)
            out.append(a)
        return out

    def argv(self, out_dir: Path, python: str) -> List[str]:
        """The command that runs it with ``python``, writing into its folder under ``out_dir``."""
        tool = ["-m", "semslam_app"] if self.kind == "app" else [str(Path(__file__).resolve().parents[1] /
                                                                       "map_offline.py")]
        return [python, *tool, *self.resolved_args(out_dir), "--output", str(self.folder(out_dir))]

    def display(self, out_dir: Path) -> str:
        """The command as a user types it (``semslam-app ...``, ``python tools/map_offline.py ...``)."""
        prog = ["semslam-app"] if self.kind == "app" else ["python", "tools/map_offline.py"]
        return shlex.join(prog + self.resolved_args(out_dir) + ["--output", str(self.folder(out_dir))])


@dataclass(frozen=True)
class Column:
    """A table column: ``key`` into a run's result, its ``header`` and number format."""

    key: str
    header: str
    fmt: str = ".2f"


@dataclass(frozen=True)
class Row:
    """A row: its ``label``, the ``run`` that measures it and the paper's figures (Replica) by column
    key (a column absent here: the paper gives none we could find)."""

    label: str
    run: Run
    paper: Dict[str, float] = field(default_factory=dict)
    #: the row's setting where a figure plots the rows against it (the sparsity in %)
    x: Optional[float] = None


@dataclass(frozen=True)
class Table:
    """A table of the report. ``summary="mean_std"`` adds a row of the mean and standard deviation of
    every column over the rows."""

    name: str
    title: str
    columns: Tuple[Column, ...]
    rows: Tuple[Row, ...]
    note: str = ""
    summary: Optional[Literal["mean_std"]] = None

    def runs(self) -> List[Run]:
        """The runs of the rows, each once, a needed run before the run that needs it."""
        out: List[Run] = []
        for r in self.rows:
            chain = []
            run: Optional[Run] = r.run
            while run is not None:
                chain.append(run)
                run = run.needs
            for run in reversed(chain):
                if run not in out:
                    out.append(run)
        return out


SPARSITY = (0.0, 0.1, 0.3, 0.5, 0.7)
SEEDS = (0, 1, 2, 3, 4)
TABLE_NAMES = ("tracking", "mapping", "semantics", "poses", "sparsity", "labels", "trials", "memory", "rgbonly")


def build_tables(dataset: str, budget: Budget, extra_dataset_args: Sequence[str] = ()) -> List[Table]:
    """Every table for ``dataset`` (``name/scene``, or a folder with ``extra_dataset_args`` such as
    ``("--format", "7scenes")``) at ``budget``."""
    ds = ["--dataset", dataset, *extra_dataset_args]
    frames = ["--max-frames", str(budget.max_frames)] if budget.max_frames else []

    def app(tag: str, *more: str) -> Run:
        views = ([] if budget.app_heldout_frames is None
                 else ["--set", f"runtime.heldout_max_frames={budget.app_heldout_frames}"])
        return Run("app", tuple(ds + frames + ["--tracker", budget.tracker, "--viewer", "none", *budget.app_args,
                                               *views, *more]), tag=tag)

    tracking = app("slam")

    def offline(tag: str, *more: str, keyframes: bool = True, views: bool = False) -> Run:
        base = ds + frames + ["--holdout-every", str(budget.holdout_every), "--eval-every", str(budget.eval_every),
                              "--max-iterations", str(budget.offline_iterations),
                              "--minutes", str(budget.offline_minutes), "--grids", "0", "--no-progress",
                              *budget.offline_args]
        if keyframes:
            base += ["--keyframes", "{needs}/keyframes.txt"]
        return Run("offline", tuple(base + list(more)), needs=tracking if keyframes else None, views=views,
                   tag=f"offline-{tag}")

    # the robust loss starts after an L2 warm start (mapping.semantic_robust_after, 500): in a budget
    # as short as the quick one's 500 iterations it would never start, and the two label rows be one
    robust_after = min(MappingConfig().semantic_robust_after, budget.offline_iterations // 3)
    app_views = RuntimeConfig().heldout_max_frames if budget.app_heldout_frames is None else budget.app_heldout_frames
    mapped = offline("keyframes", views=True)  # ORB-SLAM3's keyframes at their reference poses: the reference map
    ate_cols = (Column("kf_ate_rmse_cm", "KF ATE RMSE [cm]"), Column("kf_ate_mean_cm", "KF ATE mean [cm]"),
                Column("ate_rmse_cm", "ATE RMSE [cm]"), Column("ate_mean_cm", "ATE mean [cm]"),
                Column("keyframes", "keyframes", "d"), Column("frames", "frames", "d"))
    image_cols = (Column("depth_l1_cm", "depth L1 [cm]", ".3f"), Column("psnr_db", "PSNR [dB]"),
                  Column("ssim", "SSIM", ".3f"), Column("lpips", "LPIPS", ".3f"),
                  Column("heldout_frames", "held-out frames", "d"), Column("resolution", "resolution", "s"))
    sem_cols = (Column("total_accuracy", "TA [%]", ".1f"), Column("class_accuracy", "CAA [%]", ".1f"),
                Column("miou", "mIoU [%]", ".1f"), Column("fwiou", "fwIoU [%]", ".1f"),
                Column("keyframes", "keyframes", "d"))
    tables = [
        Table("tracking", "Tracking: ORB-SLAM3 (RGB-D) against the reference poses", ate_cols,
              (Row("ORB-SLAM3, mapping on", tracking),),
              note="ATE after SE(3) alignment (semslam-eval): of the final keyframe poses and of every tracked frame."),
        Table("mapping", "Mapping: held-out frames at full resolution", image_cols,
              (Row("offline map, ORB-SLAM3 keyframes, reference poses", mapped),
               Row("SLAM map (the app's own held-out protocol)", tracking)),
              note=f"Offline: one frame in {budget.holdout_every} is held out, never a keyframe, and one in "
                   f"{budget.eval_every} of them is rendered at full resolution from its reference pose. The app's "
                   "row renders its own held-out frames (runtime.heldout_*: a quarter of the resolution, at most "
                   f"{app_views}) at their tracked poses. LPIPS needs its weights on the machine."),
        Table("semantics", "Semantics: keyframes only against all frames", sem_cols,
              (Row("keyframes only (ORB-SLAM3's)", mapped),
               Row("all frames (held-out ones excluded)",
                   offline("all-frames", "--keyframe-every", "1", keyframes=False))),
              note=f"The same held-out frames (one in {budget.holdout_every}) and the same iterations in both rows; "
                   "a keyframe of ORB-SLAM3 that falls on a held-out frame is dropped. Per-class IoU: the figure."),
        Table("poses", "Reference poses against ORB-SLAM3 poses on the same keyframes",
              (Column("replay_ate_rmse_cm", "KF ATE RMSE [cm]"), *image_cols[:3], Column("miou", "mIoU [%]", ".1f"),
               Column("iterations", "iterations", "d")),
              (Row("reference poses", mapped),
               Row("ORB-SLAM3 poses", offline("orbslam3-poses", "--keyframe-poses", "file"))),
              note="The offline mapper replays the tracking run's keyframes.txt; ORB-SLAM3's poses are moved into the "
                   "reference frame by the SE(3) alignment of the keyframes (KF ATE is its residual) and the held-out "
                   "frames are rendered at their reference poses."),
        Table("sparsity", "Depth sparsity (a seeded random share of every depth image zeroed)",
              (Column("keyframes", "keyframes", "d"), Column("ate_rmse_cm", "ATE RMSE [cm]"),
               Column("depth_l1_cm", "depth L1 [cm]", ".3f")),
              tuple(Row(f"{round(s * 100)} %",
                        tracking if s == 0 else app(f"sparsity-{s}", "--set", f"dataset.depth_sparsity={s}"),
                        paper={"depth_l1_cm": {0.0: 0.51, 0.7: 0.56}[s]} if s in (0.0, 0.7) else {}, x=100 * s)
                    for s in SPARSITY),
              note="Each row is a whole SLAM run (tracking and mapping on the sparse depth); depth L1 of the app's "
                   "held-out frames, against the depth the loader gives (zeroed pixels are not scored)."),
        Table("labels", "Inconsistent labels: the input labels against the rendered ones",
              (Column("input_miou", "input mIoU [%]", ".1f"), Column("miou", "rendered mIoU [%]", ".1f"),
               Column("total_accuracy", "rendered TA [%]", ".1f")),
              (Row("paper's L2 loss", offline("inconsistent-l2", "--labels", "inconsistent")),
               Row("robust loss", offline("inconsistent-robust", "--labels", "inconsistent",
                                          "--mapping", "semantic_loss=robust",
                                          "--mapping", f"semantic_robust_after={robust_after}"))),
              note="semantics.labels=inconsistent: labels wrong in a share of the views (seeded); both rows score "
                   "the same held-out frames against the dataset's labels."),
        Table("trials", "Five trials (seeds 0-4): spread of a whole SLAM run",
              (Column("psnr_db", "PSNR [dB]"), Column("ssim", "SSIM", ".3f"),
               Column("depth_l1_cm", "depth L1 [cm]", ".3f"),
               Column("ate_rmse_cm", "ATE RMSE [cm]")),
              tuple(Row(f"seed {s}", tracking if s == 0 else app(f"seed-{s}", "--set", f"seed={s}")) for s in SEEDS),
              summary="mean_std",
              note="The seed drives the mapper's initialisation and sampling; ORB-SLAM3's threads add their own "
                   "spread."),
        Table("memory", "Memory of the map",
              (Column("parameters", "parameters", "d"), Column("mb_on_disk", "MB on disk"),
               Column("floor_m2", "floor [m^2]", ".1f"), Column("mb_per_m2", "MB per m^2", ".3f")),
              (Row("offline map (one network)", mapped, paper={"mb_per_m2": 1.0}),
               Row("SLAM map (all networks)", tracking)),
              note="Floor: the area of the convex hull of the mesh seen from above (its two widest axes); the "
                   "paper's 'under 25 MB for a 25 m^2 room' is an upper bound, 1 MB per m^2."),
        Table("rgbonly", "RGB-only mapping (mapping.use_depth=false, offline, reference poses)",
              (Column("depth_l1_cm", "depth L1 [cm]", ".3f"), Column("depth_scale", "depth scale", ".3f"),
               Column("psnr_db", "PSNR [dB]"), Column("miou", "mIoU [%]", ".1f")),
              (Row("RGB-D", mapped),
               Row("RGB", offline("rgb", "--mapping", "use_depth=false", "--mapping", "w_semantic=0")),
               Row("RGB + semantics", offline("rgb-semantics", "--mapping", "use_depth=false"))),
              note="Without depth the rendered depth is scaled by one least-squares factor before its L1 "
                   "(heldout.depth_aligned: scale); that factor is the depth scale column."),
    ]
    return tables


def select(tables: Sequence[Table], names: Sequence[str]) -> List[Table]:
    """The tables named (all when ``names`` is empty); ``ValueError`` naming an unknown one."""
    if not names:
        return list(tables)
    by = {t.name: t for t in tables}
    bad = [n for n in names if n not in by]
    if bad:
        raise ValueError(f"unknown table '{bad[0]}' (known: {', '.join(by)})")
    return [by[n] for n in names]
