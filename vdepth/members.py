"""An ensemble's members trained side by side (``runtime.members``, read by ``vdepth demo``).

Member 0 is the run itself (``runtime.out_dir``, seed ``runtime.seed``); member ``k`` trains in
``<out_dir>_member<k>`` with seed ``runtime.seed + k``; the ``runtime.num_threads`` are shared out,
at least one each. With one member :func:`train_members` is :func:`vdepth.runs.train_within_budget`
in this process; with more, each member runs it in a process of its own (``spawn``), all at once, so
the ensemble costs the wall clock of one run on as many cores. Each member resumes on its own from
its ``last.pt``; SIGINT or SIGTERM stops every member (each saves ``last.pt``) and raises
:class:`vdepth.runs.Interrupted`. How the members are evaluated as one: :mod:`vdepth.ensemble`.
"""
from __future__ import annotations

import dataclasses
import multiprocessing
import signal
from pathlib import Path

from .runs import Interrupted, JobError, peak_rss_mb, train_within_budget

__all__ = ["member_configs", "train_members"]

_STOP_WAIT_S = 300.0  # how long a stopped member may take to save its last.pt


def member_configs(cfg) -> list:
    """The config of each member of ``cfg`` (``runtime.members`` of them), each with ``members = 1``."""
    rt = cfg.runtime
    n = int(rt.members)
    threads = max(1, rt.num_threads // n) if rt.num_threads else 0
    out = []
    for k in range(n):
        out_dir = rt.out_dir if k == 0 else f"{str(rt.out_dir).rstrip('/')}_member{k}"
        runtime = dataclasses.replace(rt, members=1, seed=rt.seed + k, out_dir=out_dir,
                                      num_threads=rt.num_threads if n == 1 else threads,
                                      progress=rt.progress and k == 0)
        out.append(dataclasses.replace(cfg, runtime=runtime))
    return out


def _member_main(cfg, conn) -> None:
    """A member's process: train, then send ``("ok", record, peak MiB)`` or ``("error", kind, message)``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops members with SIGTERM (fit saves last.pt)
    try:
        rec = train_within_budget(cfg)
        conn.send(("ok", rec, peak_rss_mb()["self"]))
    except BaseException as e:  # noqa: BLE001 - everything goes back to the parent, which raises it
        conn.send(("error", type(e).__name__, str(e)))
    finally:
        conn.close()


def _raise_sigterm(signum, frame):
    raise Interrupted("SIGTERM")


def train_members(cfg) -> list[dict]:
    """Train every member of ``cfg`` (:func:`member_configs`) within the budget; their records, in member
    order, each with ``peak_rss_mb`` (its process's peak resident memory, MiB) when it ran in a process."""
    cfgs = member_configs(cfg)
    if len(cfgs) == 1:
        return [train_within_budget(cfgs[0])]
    ctx = multiprocessing.get_context("spawn")
    procs, conns = [], []
    for c in cfgs:
        Path(c.runtime.out_dir).mkdir(parents=True, exist_ok=True)
        parent_end, child_end = ctx.Pipe(duplex=False)
        p = ctx.Process(target=_member_main, args=(c, child_end), name=f"vdepth-member-{len(procs)}")
        p.start()
        child_end.close()
        procs.append(p)
        conns.append(parent_end)
    previous = signal.signal(signal.SIGTERM, _raise_sigterm)
    replies = []
    try:
        for k, conn in enumerate(conns):
            try:
                replies.append(conn.recv())
            except EOFError:
                replies.append(("error", "died", f"its process ended with exit code {procs[k].exitcode}"))
    except (KeyboardInterrupt, Interrupted) as e:
        for p in procs:
            if p.is_alive():
                p.terminate()  # SIGTERM: fit saves last.pt and stops
        for p in procs:
            p.join(_STOP_WAIT_S)
        raise Interrupted(f"{e or 'SIGINT'}: every member saved its last.pt; run the same command again to resume") from None
    finally:
        signal.signal(signal.SIGTERM, previous)
    for p in procs:
        p.join()
    records = []
    for k, (c, reply) in enumerate(zip(cfgs, replies)):
        if reply[0] != "ok":
            kind, message = reply[1], reply[2]
            where = f"ensemble member {k} ({c.runtime.out_dir})"
            if kind == "Interrupted":
                raise Interrupted(f"{where}: {message}")
            raise JobError(f"{where}: {message}" if kind == "JobError" else f"{where}: {kind}: {message}")
        records.append({**reply[1], "peak_rss_mb": reply[2]})
    return records
