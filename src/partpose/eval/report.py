"""Evaluation outputs: ``scores.json``, ``errors.json``, ``report.md`` and recall-vs-threshold PNG plots.

Every file is written atomically; ``scores.json`` is written last so that its presence marks a finished run.
"""

from __future__ import annotations

from pathlib import Path

from partpose.data.io import atomic_path, write_json_atomic, write_text_atomic
from partpose.eval.bop19 import SCORE_KEYS, EvalResult

_COLS = [k for k in SCORE_KEYS if k != "n_targets"]


def _fmt(x) -> str:
    if x is None:
        return "–"
    if isinstance(x, int):
        return str(x)
    return f"{100 * x:.1f}"


def _plots(out: Path, curves: dict) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []
    for key, c in curves.items():
        fig, ax = plt.subplots(figsize=(5, 3.5), dpi=100)
        ys = [float("nan") if y is None else y for y in c["y"]]
        ax.plot(c["x"], ys, "k-", lw=2, label="mean" if "per_object" in c else "all")
        for oid, yo in (c.get("per_object") or {}).items():
            ax.plot(c["x"], [float("nan") if y is None else y for y in yo], lw=1, alpha=0.7, label=f"obj {oid}")
        ax.set_xlabel(c.get("xlabel", key))
        ax.set_ylabel("recall")
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, ncol=2)
        fig.tight_layout()
        name = f"recall_{key}.png"
        with atomic_path(out / name) as tmp:
            fig.savefig(tmp, format="png")
        plt.close(fig)
        names.append(name)
    return names


def report_markdown(res: EvalResult, title: str = "", plots: list[str] | None = None) -> str:
    s = res.scores
    lines = [f"# partpose eval{': ' + title if title else ''}", ""]
    lines += ["Scores in % (BOP19 protocol; AR_x = recall averaged over the thresholds). "
              "ADD(-S), 2D proj and n cm n deg recalls and the ADD-S AUC are means over objects.", ""]
    lines += ["## Overall", "", "| metric | value |", "|---|---|"]
    for k in SCORE_KEYS:
        lines.append(f"| {k} | {_fmt(s.get(k))} |")
    lines.append("")
    lines += ["## Per object", "", "| obj_id | n_targets | " + " | ".join(_COLS) + " |",
              "|---" * (len(_COLS) + 2) + "|"]
    for oid, d in s.get("per_object", {}).items():
        lines.append(f"| {oid} | {d.get('n_targets')} | " + " | ".join(_fmt(d.get(k)) for k in _COLS) + " |")
    lines.append("")
    if s.get("notes"):
        lines += ["## Notes", ""] + [f"- {n}" for n in s["notes"]] + [""]
    if res.timings:
        lines += ["## Timing (s)", "", "| step | seconds |", "|---|---|"]
        lines += [f"| {k} | {v:.3f} |" for k, v in sorted(res.timings.items())]
        lines.append("")
    if plots:
        lines += ["## Recall vs threshold", ""] + [f"![{p}]({p})" for p in plots] + [""]
    return "\n".join(lines)


def write_outputs(out_dir, res: EvalResult, title: str = "") -> None:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plots = _plots(out, res.curves)
    write_json_atomic(out / "errors.json", res.records)
    write_text_atomic(out / "report.md", report_markdown(res, title, plots))
    write_json_atomic(out / "scores.json", {**res.scores, "timings_s": res.timings})
