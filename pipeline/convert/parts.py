"""The run's last shards as parts: a second way to write a shard, for the local pool's tail.

Run whole, each shard is one worker's, so at the end of a run workers idle while the last
shards finish (one shard on two workers: one idle throughout). So the local pool
(:func:`.executors.run_local`) runs its last ``workers`` tasks as their parts: planning
cuts each task's units into consecutive runs (:func:`cut`, kept as ``Task.parts``), a
worker converts a part into memory (:func:`run_part`: its samples encoded, its rows made),
and the driver appends the parts in order as they arrive (:func:`assemble`), so the shard's
bytes are the ones :func:`.tasks.run_task` writes. What they pay, and how it was measured:
docs/conversion.md ("Workers, resume, Ray").
"""

from __future__ import annotations

import itertools
from collections import Counter
from dataclasses import dataclass, field

from ..format.layout import shard_stem
from ..format.shards import ShardWriter, encode_sample
from ..storage.store import IoBudget, Store
from .plan import Options, Task
from .tasks import Inputs, Rejects, TaskResult, convert_units

# A task's parts by their share of its objects: equal ones, then halving, so that the last
# parts a pool runs are small and its workers finish together. The run ends when the
# slowest worker does, and equal parts leave one idle at the end (docs/benchmarks.md, "Behind the code"). The first part is
# 1/15.5 of the task, so up to 15 workers still share a single task evenly.
PART_WEIGHTS = (1.0,) * 12 + (0.5,) * 4 + (0.25,) * 4 + (0.125,) * 4


def cut(units: list, counts: list[int], merge) -> tuple:
    """Consecutive runs of ``units`` whose objects (``counts``) are in the proportions of
    PART_WEIGHTS; with fewer units than weights, one unit each. ``merge``: how a run of
    units is stored (the plan's, see :func:`.plan._cut`)."""
    if len(units) < len(PART_WEIGHTS):
        return tuple(merge((u,)) for u in units) or (merge(()),)
    total, bounds = sum(counts), list(itertools.accumulate(PART_WEIGHTS))
    parts, cur, acc = [], [], 0
    for unit, c in zip(units, counts):
        cur.append(unit)
        acc += c
        if len(parts) < len(bounds) - 1 and acc * bounds[-1] >= total * bounds[len(parts)]:
            parts.append(merge(tuple(cur)))
            cur = []
    if cur:
        parts.append(merge(tuple(cur)))
    return tuple(parts)


@dataclass
class PartResult:
    """What one part of a task converted, ready to append: its samples as
    :func:`~..format.shards.encode_sample` made them, (key, tar blocks) and their table rows,
    in order, with the rejects, out-of-range tally and DontCare count it met. Encoding here,
    in the worker, leaves the driver only the appending."""

    members: list = field(default_factory=list)
    rows: list = field(default_factory=list)
    rejects: list[dict] = field(default_factory=list)
    out_of_range: dict = field(default_factory=dict)
    dontcare: int = 0

    def add(self, sample: dict, files: dict[str, bytes]) -> None:  # a sink, like ShardWriter
        key, chunk, row = encode_sample(sample, files, validate=not self.members)
        self.members.append((key, chunk))
        self.rows.append(row)


def run_part(src_url: str, out_url: str, task: Task, part: int, opts: Options, report=None,
             budget: IoBudget | None = None) -> PartResult:
    """Convert part ``part`` of a task (its ``parts[part]`` units) into memory; the driver
    writes the parts of a shard in order (:func:`assemble`), so the bytes equal
    :func:`.tasks.run_task`'s."""
    report = report or (lambda n: None)
    result = PartResult()
    reject = Rejects(opts.on_error, shard_stem(task.split, task.index))
    oor: Counter = Counter()
    result.dontcare = convert_units(Inputs(Store(src_url, budget), out_url, task.cache), task.parts[part], task.split,
                                    opts, reject, result, oor, report)
    result.rejects, result.out_of_range = reject.items, dict(oor)
    return result


def assemble(out_url: str, task: Task, parts, budget: IoBudget | None = None) -> TaskResult:
    """The shard of a task from its parts' results (any iterable, consumed in part order as
    they arrive, so the driver appends while later parts still run)."""
    writer = ShardWriter(Store(out_url, budget), task.split, task.index)
    oor: Counter = Counter()
    rejects, dontcare = [], 0
    try:
        for p in parts:
            writer.add_part(p.members, p.rows)
            oor.update(p.out_of_range)
            rejects += p.rejects
            dontcare += p.dontcare
    except BaseException:
        writer.abort()
        raise
    return TaskResult(writer.close(), rejects, dict(oor), dontcare, writer.etag)
