"""``report.md`` and ``report.html`` for one run, or several runs side by side."""

from __future__ import annotations

import io
import json
import os
from pathlib import Path
from typing import Sequence

from evade.formats.rundir import Run, read_run
from evade.profile import flat_keys
from evade.reports import html as html_mod
from evade.reports import plots, tables

# zlib level of the figures' PNGs: 3 encodes the seven figures of a replay in 0.095 s instead of
# level 6's (Pillow's default) 0.137 s, for files 7 % larger (604 kB instead of 562 kB)
PNG_COMPRESS_LEVEL = 3


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    tmp.replace(path)


def _labels(runs: Sequence[Run]) -> list[str]:
    names = [r.name for r in runs]
    if len(set(names)) == len(names):
        return names
    return [f"{i + 1}:{n}" for i, n in enumerate(names)]


def _profile_differences(runs: Sequence[Run]) -> dict[str, list[str]]:
    """Per run label, the effective-profile keys that differ from the first run (e.g. the --set
    that made a comparison run)."""
    labels = _labels(runs)
    if len(runs) < 2 or not runs[0].profile:
        return {}
    first = flat_keys(runs[0].profile)
    out = {}
    for lab, r in zip(labels[1:], runs[1:]):
        other = flat_keys(r.profile)
        keys = sorted(k for k in set(first) | set(other) if first.get(k) != other.get(k))
        out[lab] = [f"{k} = {other.get(k)!r}" for k in keys][:12]
    return out


def write_report(run_dirs: Sequence[Path], out_dir: Path, formats: Sequence[str] = ("md", "html", "csv", "json"),
                 plots_enabled: bool = True, runs: Sequence[Run] | None = None) -> dict:
    """Write the report of ``run_dirs`` into ``out_dir``; returns what was written and what is
    missing. ``runs``: the runs themselves (e.g. the one evade replay has just written, with its
    tables in memory), used as they are instead of reading ``run_dirs`` back."""
    runs = list(runs) if runs is not None else [read_run(p) for p in run_dirs]
    labels = _labels(runs)
    metric_runs = [(lab, r.metrics) for lab, r in zip(labels, runs)]
    tbls = tables.all_tables(metric_runs)
    missing = [f"{lab}: {m}" for lab, r in zip(labels, runs) for m in r.missing]
    for lab, r in zip(labels, runs):
        for stage, why in (r.metrics.get("missing") or {}).items():
            missing.append(f"{lab}: stage {stage} not run ({why})")
        for sec in ("nav", "vse"):
            if sec in r.metrics and not r.metrics[sec].get("reference"):
                missing.append(f"{lab}: {sec} has no reference in this drive (errors not computable)")
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[str] = []
    images: dict[str, bytes] = {}
    if plots_enabled:
        run_data = [{"label": lab, "tables": r.tables, "references": r.references, "metrics": r.metrics}
                    for lab, r in zip(labels, runs)]
        for key, fig in plots.all_figures(run_data).items():
            buf = io.BytesIO()
            fig.savefig(buf, format="png", dpi=100, metadata={"Software": None},
                        pil_kwargs={"compress_level": PNG_COMPRESS_LEVEL})
            images[key] = buf.getvalue()
            _atomic_write(out_dir / f"{key}.png", images[key])
            written.append(f"{key}.png")
    title = "evade report: " + ", ".join(labels)
    intro = []
    diffs = _profile_differences(runs)
    for lab, r in zip(labels, runs):
        w = r.metrics.get("window", {})
        drive = r.meta.get("drive", "?")
        win = f"{w['t0']:.2f}..{w['t1']:.2f} s ({w.get('source')})" if w.get("t0") is not None else "none"
        line = f"{lab}: drive {drive}, evade {r.meta.get('version', '?')}, profile {r.meta.get('profile_hash', '?')}, window {win}"
        if diffs.get(lab):
            line += "; differs from " + labels[0] + ": " + ", ".join(diffs[lab])
        intro.append(line)
    if "md" in formats:
        md = [f"# {title}", ""] + [f"- {line}" for line in intro] + [""]
        if missing:
            md += ["Not in this report: " + "; ".join(missing), ""]
        md += [t.to_markdown() for t in tbls]
        md += [f"![{k}]({k}.png)\n" for k in images]
        _atomic_write(out_dir / "report.md", "\n".join(md).encode("utf-8"))
        written.append("report.md")
    if "html" in formats:
        _atomic_write(out_dir / "report.html", html_mod.render(title, intro, tbls, images, missing).encode("utf-8"))
        written.append("report.html")
    if "csv" in formats:
        for t in tbls:
            _atomic_write(out_dir / f"table_{t.key}.csv", t.to_csv().encode("utf-8"))
            written.append(f"table_{t.key}.csv")
    if "json" in formats:
        _atomic_write(out_dir / "tables.json", json.dumps([t.to_dict() for t in tbls], indent=2).encode("utf-8"))
        written.append("tables.json")
    return {"output": str(out_dir), "written": written, "missing": missing}
