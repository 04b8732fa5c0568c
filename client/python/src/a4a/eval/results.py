"""Episode results and the report: a JSONL file of finished episodes (one object per line, appended
and flushed as each episode ends, so an interrupted evaluation resumes where it stopped), and the
per-task success table with the server round-trip percentiles, as JSON and markdown."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

PERCENTILES = (50, 90, 99)


def config_fingerprint(config: Mapping[str, Any]) -> str:
    """A short hash of everything that changes what an episode means (model version, suite,
    horizons, mappings...): episodes of another configuration are never mixed into one report."""
    blob = json.dumps(config, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def episode_key(record: Mapping[str, Any]) -> tuple[int, int]:
    return int(record["task_id"]), int(record["episode"])


class ResultStore:
    """The episodes already finished, read from ``path`` (JSONL), and the appender of new ones.

    A line that does not parse (the last line of a killed run) is ignored and its episode runs
    again. Records of another configuration fingerprint make the store refuse to open, because
    the report would mix two evaluations.
    """

    def __init__(self, path: str | Path, fingerprint: str):
        self.path = Path(path)
        self.fingerprint = fingerprint
        self.records: dict[tuple[int, int], dict[str, Any]] = {}
        self.ignored_lines = 0
        if self.path.exists():
            with open(self.path, encoding="utf-8") as f:
                for line in f:
                    if not line.strip():
                        continue
                    try:
                        record = json.loads(line)
                        key = episode_key(record)
                    except (ValueError, KeyError, TypeError):
                        self.ignored_lines += 1
                        continue
                    if record.get("config") != fingerprint:
                        raise ValueError(
                            f"{self.path} holds episodes of another configuration ({record.get('config')} != {fingerprint}): "
                            "use another --out directory, or delete it to start over"
                        )
                    self.records[key] = record

    def done(self, task_id: int, episode: int) -> bool:
        return (task_id, episode) in self.records

    def append(self, record: dict[str, Any]) -> None:
        """Adds one finished episode and makes it durable before returning."""
        record = dict(record, config=self.fingerprint)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        line = json.dumps(record, separators=(",", ":")) + "\n"
        with open(self.path, "a", encoding="utf-8") as f:
            # A torn line left by a killed run must not swallow this record.
            if f.tell() > 0 and not self._ends_with_newline():
                f.write("\n")
            f.write(line)
            f.flush()
            os.fsync(f.fileno())
        self.records[episode_key(record)] = record

    def _ends_with_newline(self) -> bool:
        with open(self.path, "rb") as f:
            f.seek(-1, os.SEEK_END)
            return f.read(1) == b"\n"


def percentiles(values: Sequence[float], qs: Iterable[int] = PERCENTILES) -> dict[str, float | int | None]:
    """``{"n": count, "p50": .., "p90": .., "p99": ..}`` (linear interpolation; ``None`` when empty)."""
    arr = np.asarray(list(values), dtype=np.float64)
    out: dict[str, float | int | None] = {"n": int(arr.size)}
    for q in qs:
        out[f"p{q}"] = round(float(np.percentile(arr, q)), 3) if arr.size else None
    return out


def build_report(
    records: Iterable[Mapping[str, Any]],
    *,
    suite: str,
    task_names: Mapping[int, str],
    episodes_per_task: int,
    meta: Mapping[str, Any],
) -> dict[str, Any]:
    """The per-task success table of the requested tasks (``task_names``), the suite mean (the mean
    of the per-task rates, over tasks with at least one finished episode) and the latencies."""
    by_task: dict[int, list[Mapping[str, Any]]] = {t: [] for t in task_names}
    for r in records:
        if int(r["task_id"]) in by_task and int(r["episode"]) < episodes_per_task:
            by_task[int(r["task_id"])].append(r)
    rows = []
    for task_id in sorted(by_task):
        done = by_task[task_id]
        successes = sum(1 for r in done if r["success"])
        rows.append(
            {
                "task_id": task_id,
                "task": task_names[task_id],
                "successes": successes,
                "episodes": len(done),
                "rate": round(successes / len(done), 4) if done else None,
            }
        )
    finished = [row for row in rows if row["episodes"]]
    all_done = [r for rs in by_task.values() for r in rs]
    total_successes = sum(row["successes"] for row in rows)
    return {
        "suite": suite,
        **dict(meta),
        "tasks": rows,
        "mean_rate": round(sum(row["rate"] for row in finished) / len(finished), 4) if finished else None,
        "successes": total_successes,
        "episodes": len(all_done),
        "episodes_requested": episodes_per_task * len(task_names),
        "complete": len(all_done) == episodes_per_task * len(task_names),
        "steps": sum(int(r["steps"]) for r in all_done),
        "queries": sum(int(r["queries"]) for r in all_done),
        "round_trip_ms": percentiles([x for r in all_done for x in r.get("round_trip_ms", ())]),
        "server_ms": percentiles([x for r in all_done for x in r.get("server_ms", ())]),
    }


def _fmt_rate(rate: float | None) -> str:
    return "–" if rate is None else f"{100 * rate:.1f}%"


def _fmt_ms(stats: Mapping[str, Any]) -> str:
    if not stats.get("n"):
        return "no queries"
    return " / ".join(f"{stats[f'p{q}']:.1f}" for q in PERCENTILES) + f" ms (p50 / p90 / p99, {stats['n']} queries)"


def render_markdown(report: Mapping[str, Any]) -> str:
    """The report as a markdown document: a header, the per-task table and the latency lines."""
    lines = [f"# {report['suite']}: {report.get('model', '')}".rstrip(": "), ""]
    details = []
    for key in ("model_family", "model_version", "replan_steps", "max_steps", "seed"):
        if key in report:
            details.append(f"{key.replace('_', ' ')} {report[key]}")
    if details:
        lines += [", ".join(details) + ".", ""]
    lines += ["| task | successes / episodes | rate |", "|---|---|---|"]
    for row in report["tasks"]:
        name = str(row["task"]).replace("|", "\\|")
        lines.append(f"| {row['task_id']}: {name} | {row['successes']} / {row['episodes']} | {_fmt_rate(row['rate'])} |")
    lines.append(f"| **mean** | {report['successes']} / {report['episodes']} | **{_fmt_rate(report['mean_rate'])}** |")
    lines.append("")
    if not report["complete"]:
        lines += [f"Incomplete: {report['episodes']} of {report['episodes_requested']} episodes finished.", ""]
    lines += [
        f"- server round trip: {_fmt_ms(report['round_trip_ms'])}",
        f"- server time (a4a Timing.total): {_fmt_ms(report['server_ms'])}",
        f"- {report['steps']} policy steps, {report['queries']} queries",
        "",
    ]
    return "\n".join(lines)


def write_report(out_dir: str | Path, report: Mapping[str, Any]) -> tuple[Path, Path]:
    """Writes ``report.json`` and ``report.md`` into ``out_dir`` (atomically: no torn report)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = (out / "report.json", out / "report.md")
    for path, text in zip(paths, (json.dumps(report, indent=2) + "\n", render_markdown(report))):
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    return paths
