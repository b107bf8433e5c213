"""Bookkeeping shared by ``vdepth demo`` and ``vdepth ablate``: which preset and data, training that
resumes within one time budget, resumable stage records, hardware facts and peak memory.

Neither command trains or evaluates on its own: they call :func:`vdepth.train.fit` and
:func:`vdepth.evaluate.evaluate_drives`; this module only decides what to (re)do. Taught in
``06_evaluation`` (which reads the demo's and the ablation's results).

Resuming. ``fit``'s ``optim.time_budget_s`` counts the seconds of one invocation; a checkpoint
records the seconds spent so far (``elapsed_s``). :func:`train_within_budget` therefore resumes an
interrupted run from ``last.pt`` with the budget that is left, so an interrupted and resumed run
trains for the same total time as one that is not, and it skips a run whose record says it already
finished with this config and budget.
"""
from __future__ import annotations

import dataclasses
import json
import os
import platform
import resource
import shlex
import sys
import time
from pathlib import Path
from typing import Any

from . import atomic
from .errors import OutputError, VdepthError, writable_folder
from .run_folder import FIT_RECORD, RUN_MARKERS, clear_run_folder, remove_overwritten_leftovers

__all__ = [
    "PRESETS", "JobError", "Interrupted", "configs_dir", "choose_data", "load_job_config", "evaluation_drives",
    "training_drive_names",
    "data_root", "config_fingerprint", "budget_label", "train_within_budget", "check_resumable",
    "start_run_folder", "clear_run_folder",
    "RUN_MARKERS", "StageState", "hardware", "peak_rss_mb",
    "write_json_atomic", "command_line", "beats", "verdict", "LEVEL_RELATIVE", "fmt", "eval_device", "evaluate_checkpoint",
]

PRESETS = {"kitti": "kitti_subset_cpu.toml", "synthetic": "synthetic_cpu.toml"}  # the CPU presets in configs/
MEMORY_LIMIT_MB = 3072.0  # the demo's promise: peak resident memory under 3 GB


class JobError(VdepthError, RuntimeError):
    """A user-facing error (missing data, a bad config, an output folder made with another config)."""


class Interrupted(RuntimeError):
    """Training was stopped by SIGINT/SIGTERM; ``last.pt`` was saved and a rerun resumes from it."""


def write_json_atomic(obj, path: str | os.PathLike) -> None:
    """``obj`` as indented JSON, written atomically (non-JSON values such as paths become strings)."""
    atomic.write_json_atomic(obj, path, default=str)


def command_line() -> str:
    """The command being run, shell-quoted, as a user would type it (``vdepth ...``)."""
    argv = list(sys.argv)
    if argv and Path(argv[0]).name in ("vdepth", "cli.py", "__main__.py"):
        argv[0] = "vdepth"
    return shlex.join(argv)


def beats(a: float, b: float, digits: int = 3) -> bool:
    """``a`` is lower than ``b`` at the precision the tables print (a tie there is no win)."""
    return round(float(a), digits) < round(float(b), digits)


# Errors within this fraction of each other are called level, not a win: two 14-minute runs of one recipe
# differ by about 4% on the synthetic world (0.088 vs 0.092) and by 5-10% on the LiDAR clip (README "Results").
LEVEL_RELATIVE = 0.03


def verdict(a: float, b: float, level: float = LEVEL_RELATIVE) -> str:
    """How error ``a`` compares with error ``b``: ``"beats"`` when lower by more than ``level`` of ``b``,
    ``"does NOT beat"`` when higher by more than that, else ``"is level (within 3%) with"`` (the verb of
    the report's sentence)."""
    a, b = float(a), float(b)
    if a < b * (1.0 - level):
        return "beats"
    if a > b * (1.0 + level):
        return "does NOT beat"
    return f"is level (within {level:.0%}) with"


def fmt(value, digits: int = 3) -> str:
    """A table cell: a float with ``digits`` decimals, ``-`` for None/NaN, other values as text."""
    if value is None:
        return "-"
    if isinstance(value, float):
        return "-" if value != value else f"{value:.{digits}f}"
    return str(value)


# --------------------------------------------------------------------------------------------
# Presets and data
# --------------------------------------------------------------------------------------------

def configs_dir() -> Path:
    """The repository's ``configs/`` folder (beside the ``vdepth`` package)."""
    return Path(__file__).resolve().parents[1] / "configs"


def _kitti_root_from_env() -> str | None:
    root = os.environ.get("VDEPTH_KITTI_ROOT", "").strip()
    return root or None


def choose_data(data: str = "auto", config: str | os.PathLike | None = None) -> tuple[str, Path]:
    """``(kind, config path)``: kind ``"kitti"`` (the real subset) or ``"synthetic"``.

    ``data="auto"`` picks the KITTI subset when ``VDEPTH_KITTI_ROOT`` is set and the synthetic world
    otherwise. Without ``config`` the kind's CPU preset (:data:`PRESETS`) is used; with one, the
    kind follows its ``data.root`` ("synthetic" or a KITTI tree) and must agree with an explicit ``data``.
    """
    from .config import ConfigError, load_config

    if data not in ("auto", "kitti", "synthetic"):
        raise JobError(f"--data: expected auto, kitti or synthetic, got {data!r}")
    if config is None:
        kind = ("kitti" if _kitti_root_from_env() else "synthetic") if data == "auto" else data
        path = configs_dir() / PRESETS[kind]
        if not path.is_file():
            raise JobError(f"{path}: preset not found (is vdepth installed from a checkout with configs/?); "
                           f"pass --config FILE")
        return kind, path
    path = Path(config)
    if not path.is_file():
        raise JobError(f"--config {path}: file not found")
    try:
        root = load_config(path).data.root
    except ConfigError as e:
        raise JobError(str(e)) from None
    kind = "synthetic" if root == "synthetic" else "kitti"
    if data != "auto" and data != kind:
        raise JobError(f"--data {data} contradicts --config {path} (its data.root = {root!r} is {kind} data)")
    return kind, path


def budget_label(optim) -> str:
    """A run's budget in words: ``"750 steps (at most 14.0 min)"``, ``"14.0 min"``, ``"no time limit"``."""
    limit = None if optim.time_budget_s is None else f"{optim.time_budget_s / 60:.1f} min"
    if optim.max_steps is None:
        return limit or "no time limit"
    return f"{optim.max_steps} steps" + (f" (at most {limit})" if limit else "")


def load_job_config(config_path: str | os.PathLike, kind: str, overrides: list[str], out_dir: str | os.PathLike,
                    budget_minutes: float | None = None, synthetic_dir: str | os.PathLike | None = None):
    """The :class:`vdepth.train.Config` of one run: the preset, then ``overrides``, then the run's
    folder (``runtime.out_dir``), the budget (``--budget-minutes``) and, for the synthetic world,
    where it is written (``synthetic_dir``, unless the config names one). Errors become :class:`JobError`.

    ``--budget-minutes`` bounds the run by time alone: it lifts the preset's step cap (``optim.max_steps``)
    unless ``overrides`` set one."""
    from .config import ConfigError, load_config

    lift_cap = [] if budget_minutes is None else ["optim.max_steps=none"]  # before overrides: a --set cap wins
    sets = lift_cap + list(overrides) + [f"runtime.out_dir={out_dir}"]
    if budget_minutes is not None:
        if not 0 < budget_minutes < float("inf"):
            raise JobError(f"--budget-minutes: expected a positive number of minutes (finite), got {budget_minutes}")
        sets.append(f"optim.time_budget_s={60.0 * float(budget_minutes)}")
    try:
        cfg = load_config(config_path, sets)
        if ((cfg.data.root == "synthetic" or cfg.data.synthetic_mix) and not cfg.data.synthetic_dir
                and synthetic_dir is not None):
            cfg = load_config(config_path, sets + [f"data.synthetic_dir={synthetic_dir}"])
    except (ConfigError, ValueError) as e:
        raise JobError(str(e)) from None
    if kind == "synthetic" and cfg.data.root != "synthetic":
        raise JobError(f"{config_path}: data.root is {cfg.data.root!r}, expected 'synthetic' for --data synthetic")
    if kind == "kitti":
        root = Path(os.path.expandvars(os.path.expanduser(cfg.data.root)))
        if "$" in str(root):
            raise JobError(f"data.root {cfg.data.root!r} names an environment variable that is not set: point "
                           f"VDEPTH_KITTI_ROOT at the KITTI subset (e.g. VDEPTH_KITTI_ROOT=/path/to/kitti_raw) "
                           f"or use --data synthetic")
        if not root.is_dir():
            raise JobError(f"data.root {cfg.data.root!r} = {root}: not a folder (set VDEPTH_KITTI_ROOT to the KITTI subset)")
    return cfg


def data_root(cfg) -> str:
    """The KITTI-layout folder ``cfg`` trains on (the synthetic world's folder for root = "synthetic"; with
    ``data.synthetic_mix`` the folder linking both, made if missing: :func:`vdepth.training.datasets.training_root`)."""
    if cfg.data.synthetic_mix:
        from .training.datasets import training_root

        return training_root(cfg)
    if cfg.data.root == "synthetic":
        return os.path.expanduser(os.path.expandvars(cfg.data.synthetic_dir or str(Path(cfg.runtime.out_dir) / "synthetic_world")))
    return os.path.expanduser(os.path.expandvars(cfg.data.root))


def evaluation_drives(cfg) -> tuple[str, list[str]]:
    """``(root, drive names)`` to evaluate on: ``data.eval_drives`` (the KITTI preset: the LiDAR drives of
    another day and scene, 2011_09_30_drive_0016 and ``sfnd``, which training never sees), else
    ``data.val_drives``, or for the synthetic world without them its last drive, which training holds out."""
    from . import synthetic

    root = data_root(cfg)
    if cfg.data.eval_drives:
        return root, [v.strip("/").split("/")[-1] for v in cfg.data.eval_drives]
    if cfg.data.val_drives:
        return root, [v.strip("/").split("/")[-1] for v in cfg.data.val_drives]
    if cfg.data.root == "synthetic" and cfg.data.synthetic_drives > 1 and not cfg.data.train_drives:
        return root, [synthetic.drive_name(cfg.data.synthetic_drives - 1)]
    raise JobError("the config names no held-out drive to evaluate on: set data.val_drives "
                   "(e.g. --set 'data.val_drives=[\"2011_09_26_drive_sfnd_sync\"]')")


def training_drive_names(cfg, with_mixed: bool = True) -> list[str]:
    """Names of the drives ``cfg`` trains on: ``data.train_drives`` (and, ``with_mixed``, the synthetic
    drives ``data.synthetic_mix`` adds), else every drive of :func:`data_root` with a right camera that
    :func:`evaluation_drives` does not name."""
    if cfg.data.train_drives:
        names = [t.strip("/").split("/")[-1] for t in cfg.data.train_drives]
        if with_mixed:
            from .training.datasets import mixed_drive_names

            names += [n for n in mixed_drive_names(cfg) if n not in names]
        return names
    from .data.kitti import find_drives

    root, eval_names = evaluation_drives(cfg)
    return [d.name for d in find_drives(root) if d.has_right and d.name not in eval_names]


# --------------------------------------------------------------------------------------------
# Training within a budget, resumable
# --------------------------------------------------------------------------------------------

def config_fingerprint(cfg) -> dict:
    """The config as a dict without the fields a resumed run may change: its budget (``optim.time_budget_s``,
    ``optim.max_steps``: a larger one continues a finished run) and the progress bar."""
    d = dataclasses.asdict(cfg)
    d["optim"].pop("time_budget_s", None)
    d["optim"].pop("max_steps", None)
    d["runtime"].pop("progress", None)
    return d


def _differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _differences(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k} ({va!r} there, {vb!r} now)")
    return out


def check_resumable(cfg) -> dict | None:
    """The checkpoint ``last.pt`` in ``cfg.runtime.out_dir`` (None when there is none) after checking that it
    was trained with ``cfg`` (up to the budget): a :class:`JobError` naming the fields that differ, the
    step it holds and ``--overwrite`` otherwise."""
    from .checkpoint import load_checkpoint
    from .config import config_from_dict

    last = Path(cfg.runtime.out_dir) / "last.pt"
    if not last.is_file():
        return None
    ckpt = load_checkpoint(last)
    saved = config_fingerprint(config_from_dict(ckpt["config"], source=f"{last} (config)"))
    fingerprint = config_fingerprint(cfg)
    if saved != fingerprint:
        diff = _differences(saved, fingerprint)
        raise JobError(f"{last} was trained with another config ({'; '.join(diff[:6])}) and holds step "
                       f"{int(ckpt.get('step', 0))}; rerun with --overwrite to start afresh (it deletes the "
                       f"previous run), or use another output folder")
    return ckpt


def start_run_folder(out: str | os.PathLike, cfgs, overwrite: bool) -> None:
    """Before a job writes into ``out``: with ``overwrite`` the previous run goes (:func:`clear_run_folder`);
    without, each of ``cfgs`` (the job's trainings) must be resumable (:func:`check_resumable`): a folder of
    another config fails at once, not after the first of several trainings."""
    remove_overwritten_leftovers(out)
    if overwrite:
        clear_run_folder(out)
        return
    problem = writable_folder(out)
    if problem:
        raise OutputError(problem)
    for cfg in cfgs:
        check_resumable(cfg)


def train_within_budget(cfg) -> dict:
    """Train ``cfg`` (:func:`vdepth.train.fit`) to its end or its ``optim.time_budget_s`` in total.

    * A finished run (``fit_record.json`` beside ``last.pt`` with this config and budget) is not redone.
    * An interrupted one resumes from ``last.pt`` with the budget minus the seconds already spent; a
      checkpoint of another config is a :class:`JobError` naming the fields that differ.
    * SIGINT/SIGTERM during training raises :class:`Interrupted` (``last.pt`` is saved by ``fit``).

    Returns the record: ``status``, ``step``, ``epoch``, ``train_seconds`` (all invocations),
    ``final_metrics`` (fit's last validation), ``checkpoints``, ``log_path``, ``budget_s``,
    ``resumed_from_step``, ``skipped`` (True when nothing was trained in this call).
    """
    from .train import NonFiniteLossError, fit  # looked up at call time: tests replace train.fit

    out = Path(cfg.runtime.out_dir)
    record_path, last = out / FIT_RECORD, out / "last.pt"
    budget = cfg.optim.time_budget_s
    fingerprint = config_fingerprint(cfg)
    if record_path.is_file() and last.is_file():
        rec = json.loads(record_path.read_text())
        if (rec.get("config") == fingerprint and rec.get("budget_s") == budget
                and rec.get("max_steps") == cfg.optim.max_steps):
            return {**rec, "skipped": True}
    run_cfg, resume, resumed_from, spent = cfg, None, 0, 0.0
    if last.is_file():
        ckpt = check_resumable(cfg)
        resumed_from, spent = int(ckpt["step"]), float(ckpt.get("elapsed_s", 0.0))
        prev_status = json.loads(record_path.read_text()).get("status") if record_path.is_file() else None
        del ckpt
        resume = "last"
        if budget is not None:
            remaining = budget - spent
            if remaining <= 0:  # the budget was spent before the interruption: nothing left to train
                return _write_record(cfg, out, prev_status or "time_budget", resumed_from, skipped=True)
            run_cfg = dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, time_budget_s=remaining))
    try:
        result = fit(run_cfg, resume=resume)
    except NonFiniteLossError as e:
        raise JobError(str(e)) from None
    if result["status"].startswith("signal"):
        raise Interrupted(f"training stopped by {result['status'].split(':', 1)[1]} at step {result['step']}; "
                          f"{last} is saved: run the same command again to resume")
    return _write_record(cfg, out, result["status"], resumed_from, final_metrics=result["final_metrics"],
                         skipped=False)


def _write_record(cfg, out: Path, status: str, resumed_from: int, final_metrics: dict | None = None,
                  skipped: bool = False) -> dict:
    from .checkpoint import load_checkpoint

    ckpt = load_checkpoint(out / "last.pt")
    best = out / "best.pt"
    rec = {"config": config_fingerprint(cfg), "budget_s": cfg.optim.time_budget_s, "max_steps": cfg.optim.max_steps,
           "status": status,
           "step": int(ckpt["step"]), "epoch": int(ckpt["epoch"]), "train_seconds": float(ckpt.get("elapsed_s", 0.0)),
           "nonfinite_steps": int(ckpt.get("nonfinite_steps", 0)),
           "final_metrics": final_metrics if final_metrics is not None else _last_val(out / "train_log.jsonl"),
           "checkpoints": {"last": str(out / "last.pt"), "best": str(best) if best.is_file() else None},
           "log_path": str(out / "train_log.jsonl"), "resumed_from_step": resumed_from}
    write_json_atomic(rec, out / FIT_RECORD)
    return {**rec, "skipped": skipped}


def _last_val(log_path: Path) -> dict:
    if not log_path.is_file():
        return {}
    vals = [json.loads(ln) for ln in log_path.read_text().splitlines() if '"val"' in ln]
    return {k: v for k, v in vals[-1].items() if k not in ("kind", "step", "epoch", "seconds")} if vals else {}


# --------------------------------------------------------------------------------------------
# Stages
# --------------------------------------------------------------------------------------------

class StageState:
    """``<folder>/state.json``: the result of each finished stage with the key it was computed for.

    ``get(name, key)`` returns the stored result when the stage finished with an equal ``key``
    (its inputs), else None; ``put(name, key, result)`` records it (atomically). The key of a stage
    includes what it depends on (e.g. the training step it evaluated), so a changed input redoes it.
    """

    def __init__(self, folder: str | os.PathLike):
        self.path = Path(folder) / "state.json"
        self.data: dict[str, Any] = {"stages": {}, "invocations": []}
        if self.path.is_file():
            try:
                self.data = json.loads(self.path.read_text())
            except json.JSONDecodeError as e:
                raise JobError(f"{self.path}: not valid JSON ({e}); delete it to start the stages again") from None
            self.data.setdefault("stages", {})
            self.data.setdefault("invocations", [])

    @staticmethod
    def _norm(key) -> Any:
        return json.loads(json.dumps(key, default=str))

    def get(self, name: str, key) -> Any:
        entry = self.data["stages"].get(name)
        if entry is not None and entry.get("key") == self._norm(key):
            return entry["result"]
        return None

    def put(self, name: str, key, result) -> None:
        self.data["stages"][name] = {"key": self._norm(key), "result": self._norm(result), "finished": time.time()}
        self.save()

    def save(self) -> None:
        write_json_atomic(self.data, self.path)


# --------------------------------------------------------------------------------------------
# Hardware and memory
# --------------------------------------------------------------------------------------------

def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def hardware(device: str | None = None, threads: int | None = None) -> dict:
    """CPU model, cores (all, usable), torch version, threads (``threads``: the run's, else torch's now), device, GPU."""
    import torch

    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count()
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    info = {"cpu_model": _cpu_model(), "cpu_cores": os.cpu_count(), "cpu_cores_usable": usable,
            "torch": torch.__version__, "torch_threads": threads or torch.get_num_threads(), "device": str(device),
            "python": platform.python_version(), "platform": platform.platform()}
    if str(device).startswith("cuda") and torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


def peak_rss_mb() -> dict:
    """Peak resident memory so far (``resource.getrusage``), MiB: this process and its largest child
    (worker processes that have ended, e.g. DataLoader workers and synthetic-world writers)."""
    to_mb = 1.0 / 1024.0 if platform.system() != "Darwin" else 1.0 / (1024.0 * 1024.0)  # KiB on Linux, bytes on macOS
    return {"self": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * to_mb,
            "children": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * to_mb}


# --------------------------------------------------------------------------------------------
# Evaluation of a run
# --------------------------------------------------------------------------------------------

def eval_device(cfg):
    """The torch device a run of ``cfg`` trains on (``runtime.device``: auto = CUDA when available)."""
    import torch

    want = cfg.runtime.device
    return torch.device("cuda" if want in ("auto", "cuda") and torch.cuda.is_available() else "cpu")


def evaluate_checkpoint(cfg, checkpoint, post_process: str, depth_net=None,
                        with_pose: bool = True, row_oracle: bool = True) -> dict:
    """Depth metrics of a checkpoint (or of ``depth_net``) on the run's held-out drives
    (:func:`evaluation_drives`), metric and median-scaled side by side with the constant-depth
    predictor (:func:`vdepth.evaluate.evaluate_drives`), plus the pose network's ATE on 5-frame
    snippets where the drives have exact poses (the synthetic world), and ``by_drive``: one table per drive
    (:func:`vdepth.per_drive.tables_by_drive`, with the drive's row oracle when ``row_oracle``). JSON-ready."""
    from .checkpoint import checkpoint_label, load_depth_net, load_pose_net
    from .evaluate import evaluate_drives
    from .pose_eval import evaluate_pose
    from .per_drive import tables_by_drive

    t0 = time.time()
    root, drives = evaluation_drives(cfg)
    device = eval_device(cfg)
    if depth_net is None:
        depth_net, _ = load_depth_net(checkpoint)
    depth_net = depth_net.to(device).eval()
    try:
        res = evaluate_drives(depth_net, root, drives=drives, height=cfg.data.height, width=cfg.data.width,
                              post_process=post_process, median_scaling="both")
    except (OSError, ValueError) as e:
        raise JobError(f"evaluation on {drives} under {root}: {e}") from None
    out = {"checkpoint": checkpoint_label(checkpoint), "root": root, "drives": drives,
           "post_process": post_process, "n_frames": res["settings"]["n_frames"], "mean": res["mean"],
           "median_ratio": res.get("median_ratio"), "by_drive": tables_by_drive(res, row_oracle=row_oracle),
           "frames": [{"drive": f["drive"], "frame": f["frame"], "abs_rel_metric": f["metric"]["abs_rel"],
                       "abs_rel_median_scaled": f["median_scaled"]["abs_rel"]} for f in res["frames"]],
           "pose": None}
    pose_net = load_pose_net(checkpoint) if with_pose and checkpoint else None
    if pose_net is not None:
        try:
            p = evaluate_pose(pose_net.to(device), root, drives=drives, height=cfg.data.height,
                              width=cfg.data.width, snippet_length=5)
            out["pose"] = {k: p[k] for k in ("mean", "std", "n", "snippet_length", "mean_unscaled", "scale_ratio")}
        except FileNotFoundError:  # no exact poses (real KITTI raw without odometry poses)
            pass
        except ValueError as e:  # e.g. drives shorter than one 5-frame snippet
            out["pose"] = {"error": str(e)}
    out["seconds"] = time.time() - t0
    return out
