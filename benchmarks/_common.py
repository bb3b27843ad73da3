"""Shared helpers of the benchmark scripts (``offline.py``, ``table1.py``).

Not part of the installed package: the scripts put this folder on
``sys.path`` and import it as ``_common``. Nothing here prints; the scripts
do.

* where the shared real data lives and which trials the benchmarks use;
* the models (built once per run into a temporary folder, or built-ins);
* the unlabeled copies of a trial the labeler is given (labels replaced by
  ``*k``, columns shuffled, optionally fragmented);
* small statistics and environment helpers.
"""

from __future__ import annotations

import contextlib
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import warnings
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
#: Shared real data: ``<repo>/../shared/data/c3d`` unless ``KDLABEL_SHARED_DATA`` says otherwise.
SHARED_C3D_DIR = Path(os.environ.get("KDLABEL_SHARED_DATA", REPO_ROOT.parent / "shared" / "data" / "c3d"))
PLB4_MARKER_SET = REPO_ROOT / "examples" / "markersets" / "plb4.toml"
#: Models built from an example marker set: key -> (TOML file, shared trial it is built from,
#: note for the report).
CUSTOM_MODELS = {
    "plb4": (PLB4_MARKER_SET, "vicon_PLB4_static", ""),
    "auc23": (REPO_ROOT / "examples" / "markersets" / "auc23.toml", "qtm_auc_static", ""),
    "vicon53": (REPO_ROOT / "examples" / "markersets" / "vicon53.toml", "vicon53_squat", " (its own subject)"),
    "athlete68": (REPO_ROOT / "examples" / "markersets" / "athlete68.toml", "vicon_athlete_and_bar", " (itself)"),
}


@dataclass(frozen=True)
class TrialSpec:
    """One benchmark trial: the shared file and the model that labels it."""

    name: str
    model: str  # key of the models dict: "cmu", "pig", "plb4", "auc23", "vicon53" or "athlete68"
    group: str  # "CMU", "PiG", "PLB4", "AUC", "V53" or "ATH" (table grouping)

    @property
    def file(self) -> str:
        return f"{self.name}.c3d"


#: The trials of the accuracy requirements, in table order.
TRIALS: tuple[TrialSpec, ...] = (
    TrialSpec("cmu_06_01_probable", "cmu", "CMU"),
    TrialSpec("cmu_07_01", "cmu", "CMU"),
    TrialSpec("cmu_07_12", "cmu", "CMU"),
    TrialSpec("cmu_16_07", "cmu", "CMU"),
    TrialSpec("cmu_02_05", "cmu", "CMU"),
    TrialSpec("pig_BELT_C_motion", "pig", "PiG"),
    TrialSpec("pycgm_test_movement", "pig", "PiG"),
    TrialSpec("vicon_PLB4_walk", "plb4", "PLB4"),
    TrialSpec("qtm_auc_dynamic", "auc23", "AUC"),
    TrialSpec("vicon53_squat", "vicon53", "V53"),
    TrialSpec("vicon_athlete_and_bar", "athlete68", "ATH"),
)
TRIALS_BY_NAME = {t.name: t for t in TRIALS}

#: The trial of the speed targets ("1,500-frame 41-marker" reference, 1,854 frames).
REFERENCE_TRIAL = "cmu_02_05"
#: Trials of ``--quick``.
QUICK_TRIALS = ("cmu_02_05", "vicon_PLB4_walk")


def quiet_engine_warnings() -> None:
    """Silence numpy's RuntimeWarnings (``Mean of empty slice`` ...) that the engine lets through."""
    warnings.filterwarnings("ignore", category=RuntimeWarning)


def select_trials(spec: str | None, *, quick: bool = False) -> list[TrialSpec]:
    """Trials named by a comma-separated ``--trials`` value (default: all; ``--quick``: 2)."""
    if spec:
        names = [n.strip().removesuffix(".c3d") for n in spec.split(",") if n.strip()]
        unknown = [n for n in names if n not in TRIALS_BY_NAME]
        if unknown:
            raise SystemExit(f"--trials: unknown trial(s) {', '.join(unknown)} "
                             f"(known: {', '.join(TRIALS_BY_NAME)})")
        return [TRIALS_BY_NAME[n] for n in names]
    if quick:
        return [TRIALS_BY_NAME[n] for n in QUICK_TRIALS]
    return list(TRIALS)


def shared_file(name: str) -> Path:
    """Path of a shared C3D file; exits with a clear message when it is missing."""
    path = SHARED_C3D_DIR / name
    if not path.is_file():
        raise SystemExit(f"shared real data file not found: {path} (set KDLABEL_SHARED_DATA to "
                         f"the folder holding MANIFEST.tsv)")
    return path


@contextlib.contextmanager
def work_dir(keep: str | None, *, prefix: str) -> Iterator[str]:
    """The folder for a run's files: ``keep`` (created if needed, kept afterwards), or a
    temporary folder removed at the end."""
    if keep:
        os.makedirs(keep, exist_ok=True)
        yield keep
        return
    with tempfile.TemporaryDirectory(prefix=prefix) as tmp:
        yield tmp


def prepare_models(workdir: str | os.PathLike, needed: set[str], *, builtin: bool = False) -> dict:
    """Model spec per model key, building the trial models once into ``workdir``.

    * ``cmu``: built from ``cmu_02_05`` with marker set ``cmu41`` (``--builtin``: ``cmu41``);
    * ``pig``: the built-in ``pig``;
    * ``plb4``: built from ``vicon_PLB4_static`` with ``examples/markersets/plb4.toml``
      (there is no built-in PLB4 model, so also with ``--builtin``);
    * ``auc23``: built from ``qtm_auc_static`` with ``examples/markersets/auc23.toml``
      (likewise);
    * ``vicon53``: built from ``vicon53_squat`` itself (the only trial of its subject) with
      ``examples/markersets/vicon53.toml`` (likewise);
    * ``athlete68``: built from ``vicon_athlete_and_bar`` itself with
      ``examples/markersets/athlete68.toml`` (likewise).

    Built-in templates are generated on first use (seconds); they are loaded
    once here so that the timed runs find them cached.

    Returns
    -------
    dict
        key -> {"spec": str (what label_file is given), "how": str (for the report)}.
    """
    from kdlabel.replay.modelio import load_model
    from kdlabel.replay.offline import build_model

    models: dict[str, dict] = {}
    for key in sorted(needed):
        if key == "pig" or (key == "cmu" and builtin):
            spec = "pig" if key == "pig" else "cmu41"
            load_model(spec)  # warm the lru_cache of the built-in template
            models[key] = {"spec": spec, "how": f"built-in {spec}"}
        elif key == "cmu":
            out = os.path.join(workdir, "model_cmu41_cmu_02_05.json")
            build_model(shared_file("cmu_02_05.c3d"), marker_set_spec="cmu41", out_path=out)
            models[key] = {"spec": out, "how": "cmu41 built from cmu_02_05"}
        elif key in CUSTOM_MODELS:
            toml_path, source, note = CUSTOM_MODELS[key]
            out = os.path.join(workdir, f"model_{key}.json")
            build_model(shared_file(f"{source}.c3d"), marker_set_spec=str(toml_path), out_path=out)
            models[key] = {"spec": out, "how": f"{toml_path.name} built from {source}{note}"}
        else:
            raise ValueError(f"unknown model key {key!r}")
    return models


def trial_rng(seed: int, name: str, variant: str) -> np.random.Generator:
    """Reproducible generator per (seed, trial, variant)."""
    return np.random.default_rng([int(seed), zlib.crc32(name.encode()), zlib.crc32(variant.encode())])


def write_unlabeled_copy(trial, out_path: str | os.PathLike, *, rng: np.random.Generator,
                         fragmented: bool, truth_out_path: str | os.PathLike | None = None) -> dict:
    """Write the labeler's input for a labeled trial: labels ``*k``, columns shuffled.

    Every point column that is not a declared model output loses its label;
    with ``fragmented`` it is first cut into fragments of 0.5-3 s separated
    by gaps of at most 0.2 s (:func:`kdlabel.engine.perturb.fragment`), each
    fragment a column of its own (a column shorter than 3 s stays whole).
    The columns are shuffled and written as ``*0``, ``*1`` ... with
    :func:`kdlabel.replay.c3dio.write_new_c3d` (mm, same rate and first
    frame; no analogs, no other parameter groups, residuals 0).

    Declared model outputs (``POINT:ANGLES``, ``FORCES``, ``MOMENTS`` ...
    entries: angles, forces, not positions, computed *from* the labels) are
    left out, as ``label_file`` leaves them out of a recorded file.
    Undeclared model or virtual points (PiG's ``PELO`` ..., the BodyBuilder
    points of cmu_16_07) and unlabeled tracks (``*37`` ...) stay in, like
    markers: nothing in an unlabeled file tells them apart.

    Why not ``write_c3d(source=trial)``, which would keep the analogs: with
    ezc3d 1.7.2 a file written by it stores blank CHAR parameters (e.g.
    Vicon's ``SUBJECTS:MODELS = ['']``) with dimension [0], and
    ``write_c3d`` with such a file as source then crashes the process
    (SIGSEGV in ezc3d's write), so ``label_file`` could not label the copy.

    Parameters
    ----------
    trial : C3DTrial
        The labeled trial, from ``read_c3d``.
    out_path : str or path-like
    rng : numpy.random.Generator
    fragmented : bool

    Returns
    -------
    dict
        ``n_columns`` written, ``n_model_outputs_dropped``, ``source_column``
        (input column of every written column).
    """
    from kdlabel.engine.perturb import Perturbed, fragment, shuffle_columns
    from kdlabel.replay.c3dio import write_new_c3d

    declared = np.asarray(trial.is_model_output, dtype=bool)
    cols = np.flatnonzero(~declared)
    p = Perturbed(points_mm=trial.points_mm[:, cols], truth=cols)
    if fragmented:
        p = fragment(p, rate_hz=trial.rate_hz, rng=rng, min_fragment_s=0.5, max_fragment_s=3.0,
                     max_gap_s=0.2)
    p = shuffle_columns(p, rng=rng)
    write_new_c3d(out_path, labels=[f"*{k}" for k in range(p.points_mm.shape[1])],
                  points_mm=p.points_mm, rate_hz=trial.rate_hz, first_frame=int(trial.first_frame))
    truth_path = None
    if truth_out_path is not None:
        # The ground truth of what the labeler was given: the labeled columns, with the samples
        # the fragmentation's gaps removed taken out too (nobody can label a point that is not there).
        kept = np.full(trial.points_mm[:, cols].shape, np.nan)
        for j, src in enumerate(p.truth):
            if src >= 0:
                k = int(np.flatnonzero(cols == src)[0])
                have = ~np.isnan(p.points_mm[:, j, 0])
                kept[have, k] = p.points_mm[have, j]
        write_new_c3d(truth_out_path, labels=[trial.labels[c] for c in cols], points_mm=kept,
                      rate_hz=trial.rate_hz, first_frame=int(trial.first_frame))
        truth_path = str(truth_out_path)
    return {"n_columns": int(p.points_mm.shape[1]), "n_model_outputs_dropped": int(declared.sum()),
            "source_column": p.truth.tolist(), "truth_path": truth_path}


def first_frames(trial, n_frames: int):
    """The trial cut to its first ``n_frames`` frames (a C3DTrial like read_c3d's)."""
    import dataclasses

    return dataclasses.replace(trial, points_mm=trial.points_mm[:n_frames], raw_points=trial.raw_points[:n_frames],
                               residuals=trial.residuals[:n_frames])


def write_labeled_copy(trial, out_path: str | os.PathLike) -> int:
    """Write a trial's points as they are (labels and column order kept; declared model
    outputs left out, as ``label_file`` leaves them out of a recorded file; no analogs):
    the ``recorded`` variant of a trial cut by ``first_frames``. Returns the columns written."""
    from kdlabel.replay.c3dio import write_new_c3d

    cols = np.flatnonzero(~np.asarray(trial.is_model_output, dtype=bool))
    write_new_c3d(out_path, labels=[trial.labels[c] for c in cols], points_mm=trial.points_mm[:, cols],
                  rate_hz=trial.rate_hz, first_frame=int(trial.first_frame))
    return int(cols.size)


def _finite(value):
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if np.isfinite(v) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    if isinstance(value, np.ndarray):
        return _finite(value.tolist())
    return value


def write_json(path: str | os.PathLike, data) -> None:
    """Write ``data`` as JSON (numpy values converted, NaN and infinities as null)."""
    import json

    with open(path, "w", encoding="utf-8") as fh:
        json.dump(_finite(data), fh, indent=1, allow_nan=False)
        fh.write("\n")


def median(values) -> float:
    vals = [float(v) for v in values if v is not None and np.isfinite(v)]
    return statistics.median(vals) if vals else float("nan")


def environment() -> dict:
    """What the numbers were measured on (for the JSON reports)."""
    def git(*args: str) -> str | None:
        try:
            return subprocess.run(["git", *args], cwd=REPO_ROOT, capture_output=True, text=True,
                                  timeout=10).stdout.strip() or None
        except (OSError, subprocess.SubprocessError):
            return None

    try:
        from importlib.metadata import version
        ezc3d_version = version("ezc3d")
    except Exception:  # noqa: BLE001 - informative only
        ezc3d_version = None
    status = git("status", "--porcelain", "--untracked-files=no", "--", "engine", "replay", "daemon")
    return {
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "ezc3d": ezc3d_version,
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "git_commit": git("rev-parse", "--short", "HEAD"),
        "engine_replay_daemon_modified": bool(status),
        "shared_data": str(SHARED_C3D_DIR),
    }
