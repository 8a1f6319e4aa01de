"""The paper's evaluation of trained weights: methods and ablations on one fixed dataset.

``waldo-bench ablate --dataset DIR`` estimates each image's occlusion target (ground-truth visible
mask, unseen objects) with every variant and scores it with the BOP19 errors (preset
``occlusion``): UAR, AR and per-decile AR. Variants (paper Sec. 4.3):

* methods: ``waldo``, ``sam6d``, ``vit-ransac`` (and any other ``tasks.methods`` name);
* K in {1, 2, 4, 8, 16} coarse hypotheses and N in {1, 2, 4, 8} refinement steps (waldo weights);
* dense sampling dynamic vs uniform, and the dynamic draw by weighted farthest points vs
  proportional to visibility (waldo weights);
* pose ranking: the K refined hypotheses ranked the other way than the preset's
  (``pipeline.pose_ranking``: dense confidence or Eq. 3 fit), and the dense SVD weighted the
  other way (``pipeline.svd_weights``: foreground points only or soft on every point);
* with vs without augmentation: the waldo network trained without the occlusion-focused
  augmentations (``waldo_noaug`` weights, ``waldo-bench train --preset waldo --augment sam6d``)
  under waldo's inference, and the sam6d-trained network run with WALDO's inference switches,
  which separates what training adds from what the inference extensions add.

A variant's ``weights_of`` names whose weights it runs: a ``--weights`` key, else the shipped
``waldo/weights/<name>.pt`` (``-`` read as ``_``); a variant whose weights exist nowhere is
skipped with a warning.

Ablations run on the first ``--ablation-per-decile`` images of every decile to bound the cost;
the methods on all of them. Results go to a JSON file and a markdown table.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from atomic_files import write_text_atomic

__all__ = ["Variant", "default_variants", "run_ablation", "markdown", "write_results", "record_evaluation"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Variant:
    """One evaluated configuration. ``overrides``: dotted ``WaldoConfig`` fields (e.g. pipeline.hypotheses)."""

    name: str
    method: str
    overrides: tuple[tuple[str, Any], ...] = ()
    weights_of: str | None = None  # whose trained weights (default: the method's own)
    group: str = "methods"


def default_variants(methods: tuple[str, ...] = ("waldo", "sam6d", "vit-ransac")) -> list[Variant]:
    from waldo.config import preset

    base = preset("waldo").pipeline
    out = [Variant(m, m) for m in methods]
    # the default again on the ablation subset, so every ablation row has a reference on the same instances
    out.append(Variant("waldo default (ablation subset)", "waldo", weights_of="waldo", group="reference"))
    for k in (1, 2, 4, 8, 16):
        if k != base.hypotheses:
            out.append(Variant(f"waldo K={k}", "waldo", (("pipeline.hypotheses", k),), group="K"))
    for n in (1, 2, 4, 8):
        if n != base.refine_steps:
            out.append(Variant(f"waldo N={n}", "waldo", (("pipeline.refine_steps", n),), group="N"))
    out.append(Variant("waldo uniform sampling", "waldo", (("pipeline.sampling", "uniform"),), group="sampling"))
    if base.sampling == "dynamic" and base.sampling_method == "fps":  # the paper's draw proportional to visibility
        out.append(Variant("waldo dynamic, proportional draw", "waldo", (("pipeline.sampling_method", "gumbel"),), group="sampling"))
    other = "confidence" if base.pose_ranking == "fit" else "fit"
    # the confidence ranks refined poses only (the unrefined ones have none)
    ranking = (("pipeline.pose_ranking", other),) + ((("pipeline.refine_guard", False),) if other == "confidence" else ())
    out.append(Variant(f"waldo ranked by {other}", "waldo", ranking, group="ranking"))
    if base.refine_guard:
        out.append(Variant("waldo without the refinement guard", "waldo", (("pipeline.refine_guard", False),), group="ranking"))
    svd = "soft" if base.svd_weights == "foreground" else "foreground"
    out.append(Variant(f"waldo dense SVD weights {svd}", "waldo", (("pipeline.svd_weights", svd),), group="svd"))
    out.append(
        Variant("waldo net trained without occlusion augmentations", "waldo", weights_of="waldo-noaug", group="augmentation")
    )
    out.append(
        Variant(
            "sam6d net + WALDO inference",
            "sam6d",
            (
                ("pipeline.sampling", base.sampling),
                ("pipeline.sampling_method", base.sampling_method),
                ("pipeline.visibility_power", base.visibility_power),
                ("pipeline.visibility_pass", base.visibility_pass),
                ("pipeline.hypotheses", base.hypotheses),
                ("pipeline.refine_steps", base.refine_steps),
                ("pipeline.pose_ranking", base.pose_ranking),
                ("pipeline.refine_guard", base.refine_guard),
            ),
            group="augmentation",
        )
    )
    return out


def parse_variant(text: str) -> Variant:
    """``NAME=METHOD[:FIELD=VALUE,...]`` (values read as YAML scalars) -> a ``Variant`` on the
    ablation subset, e.g. ``"K16 N1=waldo:pipeline.hypotheses=16,pipeline.refine_steps=1"``."""
    import yaml

    from tasks.errors import TasksError

    name, sep, rest = text.partition("=")
    method, fields = rest, ""
    head, colon, tail = rest.rpartition(":")
    if colon and "=" in tail:  # a plug-in's import path has a ':' of its own
        method, fields = head, tail
    if not sep or not name.strip() or not method.strip():
        raise TasksError(f"--variant {text!r}: expected NAME=METHOD[:FIELD=VALUE,...]")
    overrides = []
    for item in filter(None, (f.strip() for f in fields.split(","))):
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise TasksError(f"--variant {text!r}: {item!r} is not FIELD=VALUE (e.g. pipeline.hypotheses=16)")
        overrides.append((key.strip(), yaml.safe_load(value)))
    if overrides and method.strip() not in ("waldo", "sam6d"):
        raise TasksError(f"--variant {text!r}: config fields apply to waldo or sam6d only")
    return Variant(name.strip(), method.strip(), tuple(overrides), group="custom")


def _weights_for(variant: Variant, weights: dict[str, str | None]) -> str | None:
    """The checkpoint a variant runs; None = the method's own shipped weights."""
    owner = variant.weights_of or variant.method
    if owner in weights:
        return weights[owner]
    if owner == variant.method:
        return None
    from waldo.checkpoint import default_weights_path

    return str(default_weights_path(owner.replace("-", "_")))


def _estimator(variant: Variant, weights: dict[str, str | None], seed: int) -> Any:
    from tasks.methods import build_estimator

    if variant.method in ("waldo", "sam6d") and (variant.overrides or variant.weights_of):
        from waldo.config import preset
        from waldo.pipeline import WaldoEstimator

        config = preset(variant.method).replace(**dict(variant.overrides))
        return WaldoEstimator(config, weights=_weights_for(variant, weights), seed=seed)
    return build_estimator(variant.method, weights=weights.get(variant.method), seed=seed)


def run_ablation(
    dataset_dir: str | os.PathLike[str],
    variants: list[Variant],
    weights: dict[str, str | None] | None = None,
    ablation_per_decile: int | None = 10,
    seed: int = 0,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Estimate and score every variant; returns one JSON-able result per variant."""
    from sim_scenes.bop import BopDataset
    from tasks.evaluation.estimate import estimate_dataset, images_per_decile
    from tasks.evaluation.splits import warn_if_test_targets
    from tasks.scoring import score_poses
    from tasks.scoring.recall import dataset_images, load_scoring_models

    weights = dict(weights or {})
    dataset = BopDataset(dataset_dir)
    warn_if_test_targets(dataset_dir)  # an ablation chooses: on the validation split
    images = dataset_images(dataset, "occlusion")
    models = load_scoring_models(dataset, {g.obj_id for im in images for g in im.gts})
    subset = images_per_decile(dataset, ablation_per_decile)
    results = []
    for variant in variants:
        only = None if variant.group == "methods" else subset
        path = _weights_for(variant, weights) if variant.weights_of else None
        if path is not None and path != "random" and not Path(path).is_file():
            log.warning("skipping %r: no weights at %s (pass --weights %s=PATH)", variant.name, path, variant.weights_of)
            continue
        estimator = _estimator(variant, weights, seed)
        t0 = time.perf_counter()
        run = estimate_dataset(dataset, estimator, targets="occlusion", seed=seed, only_images=only, progress=progress,
                               desc=variant.name)
        wall = time.perf_counter() - t0
        scored_images = [im for im in images if only is None or (im.scene_id, im.im_id) in only]
        scores = score_poses(scored_images, run.rows, models, preset="occlusion")
        results.append(
            {
                "variant": asdict(variant),
                "n_instances": scores.n_targets,
                "n_estimates": len(run.rows),
                "uar": scores.uar,
                "ar": scores.ar,
                "ar_vsd": scores.ar_vsd,
                "ar_mssd": scores.ar_mssd,
                "ar_mspd": scores.ar_mspd,
                "per_decile_ar": [d.ar for d in scores.per_decile],
                "per_decile_count": [d.count for d in scores.per_decile],
                "median_instance_s": float(np.median(run.instance_times_s)) if run.instance_times_s else None,
                "wall_s": wall,
            }
        )
    return results


def markdown(results: list[dict[str, Any]], command: str) -> str:
    lines = [f"Command: `{command}`", "", "| variant | instances | UAR | AR | low-5 AR | " + " | ".join(f"d{d}" for d in range(10))
             + " | median s |", "|" + "---|" * 16]
    for r in results:
        dec = r["per_decile_ar"]
        low = [v for v in dec[:5] if v is not None]
        cells = " | ".join("–" if v is None else f"{v:.2f}" for v in dec)
        med = "–" if r["median_instance_s"] is None else f"{r['median_instance_s']:.2f}"
        lines.append(
            f"| {r['variant']['name']} | {r['n_instances']} | {r['uar']:.3f} | {r['ar']:.3f} | "
            f"{(np.mean(low) if low else float('nan')):.3f} | {cells} | {med} |"
        )
    return "\n".join(lines) + "\n"


def write_results(results: list[dict[str, Any]], json_path: Path, md_path: Path, command: str) -> None:
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(results, indent=2), encoding="utf-8")
    md_path.write_text(markdown(results, command), encoding="utf-8")


_SCORING_NOTE = "BOP19 VSD/MSSD/MSPD, preset 'occlusion' (each image's controlled target); UAR = mean over deciles and metrics"


def record_evaluation(
    record_path: Path,
    results: list[dict[str, Any]],
    command: str,
    dataset_note: str,
    key: str = "evaluation",
) -> None:
    """Store the evaluation in a shipped weights record (``waldo/weights/<name>.json``,
    under ``meta.<key>``: ``evaluation``, or ``selection`` / ``selection_meshes`` for the
    validations that chose the inference switches), replacing an older one; written atomically."""
    from waldo.errors import WeightsError

    try:
        record = json.loads(record_path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise WeightsError(f"--record {record_path}: not a readable weights record ({exc})") from exc
    if not isinstance(record, dict) or not isinstance(record.get("meta"), dict):
        raise WeightsError(f"--record {record_path}: expected a weights record with a 'meta' section (waldo/weights/*.json)")
    rows = [{**{k: v for k, v in r.items() if k != "variant"}, "variant": r["variant"]["name"]} for r in results]
    record["meta"][key] = {"dataset": dataset_note, "scoring": _SCORING_NOTE, "command": command, "results": rows}
    write_text_atomic(record_path, json.dumps(record, indent=2))
