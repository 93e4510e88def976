"""Ablation report: PSNR / SSIM against real images and KID to real for renders, translated renders, real halves.

PSNR/SSIM follow seed 000's Table 1 in spirit (generated vs camera images; see ``metrics`` for the pairing we chose,
which the seed does not state). KID is on EfficientNet-Lite0 features (``metrics.FeatureExtractor``). The real
set for LM-O is the 40 dev images of scene 2, images only: every number here depends on those 40 images."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from partpose.realism.metrics import FeatureExtractor, kid, paired_scores, psnr, ssim


def _row(name, images, real, feats_real, extract, inputs=None, masks=None, **extra) -> dict:
    from partpose.realism.translate import geometry_check

    f = extract(images)
    k, k_std = kid(f, feats_real)
    row = {"name": name, **paired_scores(images, real), "kid": k, "kid_std": k_std, "n": len(images), **extra}
    if inputs is not None:  # how much of the input survives the translation, and whether it moved
        row["psnr_to_input_db"] = float(np.mean([psnr(a, b) for a, b in zip(images, inputs)]))
        row["ssim_to_input"] = float(np.mean([ssim(a, b) for a, b in zip(images, inputs)]))
        geo = [geometry_check(a, b, m) for a, b, m in zip(inputs, images, masks or [[]] * len(images))]
        row["shift_px_median"] = float(np.median([g["shift_px"] for g in geo]))
        ratios = [g["edge_ratio_after"] / g["edge_ratio_before"] for g in geo if np.isfinite(g["edge_ratio_after"])]
        row["mask_edge_kept"] = float(np.mean(ratios)) if ratios else float("nan")
    return row


def ablation_rows(runs: list[Path], synthetic: list[np.ndarray], real: list[np.ndarray], masks=None,
                  progress=True) -> list[dict]:
    """One row per image set: renders, each run's translated renders, and real half A vs real half B (the floor).
    ``masks``: per synthetic image its visible masks, for the geometry check (``translate.geometry_check``)."""
    from tqdm import tqdm

    from partpose.realism.trainer import load_generator
    from partpose.realism.translate import translate_image

    extract = FeatureExtractor()
    feats_real = extract(real)
    rows = [_row("renders (not translated)", synthetic, real, feats_real, extract)]
    for run in runs:
        g, s = load_generator(run)
        info = {}
        if (Path(run) / "run.json").exists():
            from partpose.data.io import read_json

            j = read_json(Path(run) / "run.json")
            info = {"steps": j["steps"], "train_s": j["elapsed_s"]}
        tr = [translate_image(g, im) for im in tqdm(synthetic, desc=f"translate {Path(run).name}", disable=not progress)]
        rows.append(_row(f"{s.preset} ({Path(run).name})", tr, real, feats_real, extract, inputs=synthetic, masks=masks,
                         **info))
    h = len(real) // 2
    ref = _row("real half A vs real half B", real[:h], real[h:], extract(real[h:]), extract)
    rows.append(ref)
    return rows


def markdown(rows: list[dict], note: str = "") -> str:
    out = ["| image set | n | PSNR dB vs real | SSIM vs real | KID to real (+- std over subsets) | PSNR / SSIM vs own input |"
           " shift px (median) | mask-edge kept | steps | train s |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        inp = f"{r['psnr_to_input_db']:.2f} / {r['ssim_to_input']:.3f}" if "psnr_to_input_db" in r else ""
        inp += f" | {r['shift_px_median']:.2f} | {r['mask_edge_kept']:.2f}" if "shift_px_median" in r else " | |"
        out.append(f"| {r['name']} | {r['n']} | {r['psnr_db']:.2f} | {r['ssim']:.3f} | {r['kid']:.3g} +- "
                   f"{r['kid_std']:.2g} | {inp} | {r.get('steps', '')} | {r.get('train_s', '')} |")
    return "\n".join(out) + ("\n\n" + note if note else "") + "\n"
