"""``monobev-data vacuum``: delete the files that no retained version lists.

A version is retained if it is the current one, one of the newest ``keep``, or younger
than ``older_than``; with both options a version is dropped only if neither retains it.
Only files in ``_history/`` are deleted (the current version's files are never there), and
only those that a dropped version lists and no retained one does. The dropped versions are
recorded in ``_versions/vacuumed.json`` before any file goes, so a pinned read of one
fails with one line instead of half-reading it; their records stay, for ``log``.
Vacuum takes the writer's lock (and finishes an unpublished commit first). A reader pinned
to a version that a vacuum drops loses its files: vacuum what no job reads any more.
"""

from __future__ import annotations

import datetime as dt
import re
from dataclasses import dataclass, field

from ..storage.files import canonical_json
from ..storage.store import IoBudget, Store
from . import commit as K
from .lock import writer_lock
from . import layout as L
from . import manifest as M
from . import versions as V

_DURATION = re.compile(r"^(\d+(?:\.\d+)?)([smhdw])$")
_UNIT_S = {"s": 1, "m": 60, "h": 3600, "d": 86400, "w": 7 * 86400}


def parse_duration(text: str) -> dt.timedelta:
    """``"90s"``, ``"30m"``, ``"12h"``, ``"7d"``, ``"2w"`` -> timedelta; ValueError otherwise."""
    m = _DURATION.match(text.strip())
    if not m:
        raise ValueError(f"duration {text!r} is not a number with a unit (s, m, h, d or w), e.g. 7d")
    return dt.timedelta(seconds=float(m.group(1)) * _UNIT_S[m.group(2)])


@dataclass
class Plan:
    retained: list[int] = field(default_factory=list)
    dropped: list[int] = field(default_factory=list)
    files: list[tuple[str, int]] = field(default_factory=list)  # (name under _history/, bytes)

    @property
    def bytes(self) -> int:
        return sum(n for _, n in self.files)


def plan(out: Store, keep: int | None, older_than: dt.timedelta | None, now: dt.datetime | None = None) -> Plan:
    """What a vacuum would delete (reads every version record)."""
    if keep is None and older_than is None:
        raise ValueError("say what to keep: --keep N (the newest N versions) and/or --older-than DURATION")
    if keep is not None and keep < 1:
        raise ValueError(f"--keep must be >= 1 (the current version is always kept), got {keep}")
    current = V.version_of(V.read_version(out))
    now = now or dt.datetime.now(dt.timezone.utc)
    gone = V.vacuumed(out)
    records = {n: V.read_record(out, n) for n in V.numbers(out) if n <= current}
    newest = sorted(records, reverse=True)[:keep] if keep is not None else []
    p = Plan()
    for n, rec in sorted(records.items()):
        young = older_than is not None and rec["time"] and now - dt.datetime.fromisoformat(rec["time"]) < older_than
        (p.retained if n == current or n in newest or young else p.dropped).append(n)
    keep_names = {f["name"] for n in p.retained for f in M.listed_files(records[n]["manifest"])}
    doomed = sorted({f["name"] for n in p.dropped if n not in gone for f in M.listed_files(records[n]["manifest"])} - keep_names)
    for name in doomed:
        where = L.attic(name)
        if out.exists(where):
            p.files.append((where, out.size(where)))
    return p


def vacuum(url: str, keep: int | None = None, older_than: dt.timedelta | None = None, *, delete: bool = False,
           break_lock: bool = False, budget: IoBudget | None = None) -> Plan:
    """Plan a vacuum of the dataset at ``url`` and, with ``delete``, carry it out."""
    out = Store(url, budget)
    with writer_lock(out, break_lock=break_lock):
        K.roll_forward(out, V.read_version(out) if out.exists(L.MANIFEST) else None)
        p = plan(out, keep, older_than)
        if delete and p.dropped:
            doc = {"format": "monobev-vacuumed", "version": 1, "versions": sorted(V.vacuumed(out) | set(p.dropped)),
                   "time": V.now()}
            out.write_bytes(L.VACUUMED, canonical_json(doc))  # first: a pinned read of a dropped version fails cleanly
            for name, _ in p.files:
                out.rm(name)
    return p
