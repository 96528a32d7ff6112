"""The run's time budgets and its report: rows printed as they land, ``bench.json`` and ``bench.md``."""
from __future__ import annotations

import json
import os
import time
from typing import Any, Dict, List, Optional


class Budget:
    """Per-section time budgets plus a limit on the whole run.

    A row is skipped when the time left (in its section, or overall) is less
    than the expected cost of a row: the last row of that section, or
    ``estimates[section]`` for its first.
    """

    def __init__(self, budgets: Dict[str, float], max_seconds: float, estimates: Dict[str, float]):
        self.budgets, self.max_seconds, self.estimates = budgets, max_seconds, estimates
        self.t0 = time.perf_counter()
        self.started: Dict[str, float] = {}
        self.last: Dict[str, float] = {}

    def start(self, section: str) -> None:
        """Mark the start of ``section``."""
        self.started[section] = time.perf_counter()

    def refuse(self, section: str) -> Optional[str]:
        """Why the next row of ``section`` must be skipped, or None if it may run."""
        now = time.perf_counter()
        need = self.last.get(section, self.estimates.get(section, 0.0))
        left = self.budgets[section] - (now - self.started[section])
        if left <= 0 or left < need:
            return f"skipped: section budget {self.budgets[section]:.0f}s (next row ~{need:.0f}s)"
        if self.max_seconds - (now - self.t0) < need:
            return f"skipped: run limit {self.max_seconds:.0f}s (next row ~{need:.0f}s)"
        return None

    def done(self, section: str, seconds: float) -> None:
        """Record that a row of ``section`` took ``seconds``."""
        self.last[section] = seconds


class Report:
    """Collects rows, prints each as it lands, rewrites ``bench.json`` every time."""

    def __init__(self, out_dir: str, meta: Dict[str, Any]):
        os.makedirs(out_dir, exist_ok=True)
        self.out_dir, self.meta = out_dir, meta
        self.rows: List[Dict[str, Any]] = []
        self.sections: Dict[str, Dict[str, float]] = {}
        self.comparison: Dict[str, Any] = {}

    def add(self, row: Dict[str, Any]) -> None:
        """Append ``row``, print it and save the JSON."""
        self.rows.append(row)
        print(f"[{row['section']}] {row['name']}: {_fmt_value(row)} {row.get('unit', '')} "
              f"({row['status']})", flush=True)
        self.save()

    def save(self) -> str:
        """Write ``bench.json`` and a provisional ``bench.md`` (so a killed run keeps a table); returns the JSON's path."""
        path = os.path.join(self.out_dir, "bench.json")
        with open(path, "w") as f:
            json.dump(dict(meta=self.meta, sections=self.sections, comparison=self.comparison,
                           rows=self.rows), f, indent=1, default=str)
        with open(os.path.join(self.out_dir, "bench.md"), "w") as f:
            f.write(f"(in progress: {len(self.rows)} rows so far; the finished run rewrites this file)\n\n"
                    + self.table() + "\n")
        return path

    def table(self) -> str:
        """The rows as a Markdown table (settings in the last column)."""
        head = ("section", "row", "value", "unit", "min..max", "extra", "1st call s", "jit cache",
                "status", "settings")
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for r in self.rows:
            ok = r["status"].startswith("ok")
            spread = f"{r['min']:,.0f}..{r['max']:,.0f}" if ok else ""
            first = f"{r['first_call_s']:.1f}" if ok and r.get("first_call_s") is not None else ""
            cache = "" if not ok else "n/a" if r.get("cache_size") is None else str(r["cache_size"])
            cells = (r["section"], r["name"], _fmt_value(r), r.get("unit", ""), spread, _extra(r), first,
                     cache, r["status"], _fmt_settings(r.get("settings", {})))
            lines.append("| " + " | ".join(cells) + " |")
        return "\n".join(lines)


def _fmt_value(row: Dict[str, Any]) -> str:
    return f"{row['value']:,.0f}" if row["status"].startswith("ok") else "-"


def _extra(row: Dict[str, Any]) -> str:
    if not row["status"].startswith("ok"):
        return ""
    flops = f"{row['gflop_per_update']:.3g} GFLOP/update, {row['tflop_per_s']:.3g} TFLOP/s" \
        if "tflop_per_s" in row else ""
    if row["section"] in ("seeds", "groups"):
        return f"per seed {row['per_seed']:,.0f} updates/s" + (f"; {flops}" if flops else "")
    if row["section"] == "updates":
        return flops
    if row["section"] == "e2e":
        return f"{row['updates_per_s']:,.0f} updates/s"
    return ""


def _fmt_settings(settings: Dict[str, Any]) -> str:
    return " ".join(f"{k}={v}" for k, v in settings.items()).replace("|", "/")
