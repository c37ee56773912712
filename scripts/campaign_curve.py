"""The training campaign's validation curve: CSV (and a PNG) from its log and extra evaluations.

    python scripts/campaign_curve.py [--log outputs/campaign/log.jsonl] [--eval STEP=DIR ...]
        [--batch 3] [--out campaign/curve.csv] [--png campaign/curve.png]

Rows come from the log's validation lines (``kind`` ``val``; a ``val_rescore`` line, best.pt
scored again when a resume changed the validation, counts at best.pt's step) and from
``--eval STEP=DIR`` (``sibcl-fg evaluate`` outputs on the same validation split, e.g. of the
starting weights at step 0 or of ``last.pt`` between validations; ``--eval-source`` names
their source, default ``evaluate``). Columns: step, samples
(step x batch), train_hours (wall clock of the training processes up to that step, summed
over the stretches of the log), source (``train_val``: at the training sizes;
``val_512px_5000pts``: at other sizes, see ``data.val_sample``; ``evaluate``), position /
lateral / longitudinal / yaw medians and lost share, and the worst drive's median position error
with that drive (``worst_drive_position_m``, ``worst_drive``: from the line's ``val_by_drive``,
empty where it has none; the pooled median hid a validation town getting worse).
Existing rows of ``--out`` are kept (a campaign spans sessions); a step is written once.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

COLUMNS = ("step", "samples", "train_hours", "source", "position_median_m", "lateral_median_m",
           "longitudinal_median_m", "yaw_median_deg", "lost_pct", "worst_drive_position_m",
           "worst_drive")  # fmt: skip


def _row(step: int, batch: int, hours: float | None, source: str, m: dict,
         by_drive: dict | None = None) -> dict:  # fmt: skip
    def med(axis: str) -> float | None:
        v = (m.get(axis) or {}).get("median")
        return None if v is None else round(float(v), 4)

    pos = m.get("position_median_m")
    worst = max(by_drive.items(), key=lambda kv: kv[1]["position_m"]) if by_drive else None
    return {"step": step, "samples": step * batch,
            "train_hours": None if hours is None else round(hours, 3), "source": source,
            "position_median_m": None if pos is None else round(float(pos), 4),
            "lateral_median_m": med("lateral"), "longitudinal_median_m": med("longitudinal"),
            "yaw_median_deg": med("yaw"), "lost_pct": m.get("lost_pct"),
            "worst_drive_position_m": None if worst is None else round(worst[1]["position_m"], 4),
            "worst_drive": None if worst is None else worst[0]}  # fmt: skip


TRAIN_IMAGE_SIZE = (416, 128)
"""px (w, h): the campaign's training ground images, which its validations used until
``data.val_sample.image_size`` set the evaluation's 624 x 192."""


def source_of(entry: dict) -> str:
    """A validation line's source: ``train_val`` (the training's sizes; lines written before
    the protocol was logged) or ``val_<crop>px_<points>pts`` (``data.val_sample`` set), with
    ``_bnbatch`` when BatchNorm used each forward's statistics (``model.norm_stats=batch``) and
    ``_it<N>`` when the line logs the LM iterations it ran (``val_solver_iterations``; lines
    without it ran the training's), and ``_img<W>x<H>`` when the ground images were not
    :data:`TRAIN_IMAGE_SIZE` (lines before the sixth session of 2026-12-24 validated at it)."""
    p = entry.get("protocol")
    if not p:
        return "train_val"
    suffix = "_bnbatch" if p.get("norm_stats") == "batch" else ""
    if p.get("solver_iterations") is not None:
        suffix += f"_it{int(p['solver_iterations'])}"
    size = p.get("image_size")
    if size is not None and tuple(size) != TRAIN_IMAGE_SIZE:
        suffix += f"_img{int(size[0])}x{int(size[1])}"
    return f"val_{p['sat_size_px']}px_{p['n_points']}pts{suffix}"


def train_hours(log: list[dict]) -> dict[int, float]:
    """Step -> wall-clock hours of training up to it (``time`` restarts with each stretch)."""
    out, offset, last_t = {}, 0.0, 0.0
    for e in log:
        t = float(e.get("time", 0.0))
        if t < last_t:  # a new stretch
            offset += last_t
        last_t = t
        out[int(e["step"])] = (offset + t) / 3600.0
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--log", type=Path, default=Path("outputs/campaign/log.jsonl"))
    ap.add_argument("--eval", nargs="*", default=[])
    ap.add_argument(
        "--eval-source",
        default="evaluate",
        help="the source column of the --eval rows (e.g. val_512px_5000pts when "
        "they score the validation frames as the training's validation does)",
    )
    ap.add_argument("--batch", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path("campaign/curve.csv"))
    ap.add_argument("--png", type=Path, default=Path("campaign/curve.png"))
    a = ap.parse_args()
    log = (
        [json.loads(ln) for ln in a.log.read_text().splitlines() if ln.strip()]
        if a.log.is_file()
        else []
    )
    hours_logged = train_hours(log)

    def hours_at(step: int) -> float | None:
        """Hours at the last logged step <= ``step`` (0 at step 0)."""
        done = [s for s in hours_logged if s <= step]
        return hours_logged[max(done)] if done else (0.0 if step == 0 else None)

    rows: dict[tuple[int, str], dict] = {}
    if a.out.is_file():
        with open(a.out, newline="") as fh:
            for r in csv.DictReader(fh):
                rows[(int(r["step"]), r["source"])] = r
    for e in log:
        if e.get("kind") in ("val", "val_rescore"):
            # a rescore is best.pt's score under a changed validation, at best.pt's step
            st = int(e["best_step"] if e["kind"] == "val_rescore" else e["step"])
            src = source_of(e)
            rows[(st, src)] = _row(st, a.batch, hours_at(st), src, e["val"], e.get("val_by_drive"))
    for item in a.eval:
        step_s, _, path = item.partition("=")
        m = json.loads((Path(path) / "metrics.json").read_text())
        st = int(step_s)
        rows[(st, a.eval_source)] = _row(st, a.batch, hours_at(st), a.eval_source, m)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    ordered = [rows[k] for k in sorted(rows)]
    with open(a.out, "w", newline="") as fh:
        w = csv.DictWriter(fh, COLUMNS)
        w.writeheader()
        for r in ordered:
            w.writerow({k: r.get(k) for k in COLUMNS})
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 3.2))
        sources = sorted({r["source"] for r in ordered})
        for src in sources:
            mk = {"train_val": "o-", "evaluate": "s--"}.get(src, "^-")
            pts = [
                (int(r["samples"]), float(r["position_median_m"]))
                for r in ordered
                if r["source"] == src and r.get("position_median_m") not in (None, "")
            ]
            if pts:
                ax.plot(*zip(*pts, strict=True), mk, label=src)
            worst = [
                (int(r["samples"]), float(r["worst_drive_position_m"]))
                for r in ordered
                if r["source"] == src and r.get("worst_drive_position_m") not in (None, "")
            ]
            if worst:
                ax.plot(*zip(*worst, strict=True), ":", label=f"{src}, worst drive")
        ax.set_xlabel("training samples")
        ax.set_ylabel("validation position median (m)")
        ax.set_yscale("log")  # metres early, decimetres late
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
        fig.tight_layout()
        fig.savefig(a.png, dpi=110)
    except ImportError:
        pass
    print(f"wrote {a.out} ({len(ordered)} rows)")


if __name__ == "__main__":
    main()
