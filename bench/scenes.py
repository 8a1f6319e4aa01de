"""Scene-generation speed (controlled-visibility scenes, 8 objects, 640x480) and decile hit rate.

    waldo-bench bench scenes [--scenes 20] [--seed 0]     # medians per scene and per stage
    waldo-bench bench scenes --hit-rate N                 # N requests per visibility decile: bands met

Each scene: target + 4 distractors + 3 occluders (8 objects), physics settling, occlusion
search for a visibility decile (cycling through all ten), then RGB-D, segmentation and every
instance's amodal mask at full resolution. Printed: medians per scene of the total and of each
stage, and the ratio of the total to the renders no scene can avoid (one full-resolution pass).
"""

from __future__ import annotations

import argparse
import logging
import os
import time
from typing import Any

import numpy as np
from tqdm import tqdm

__all__ = ["run_scene_benchmark", "run_decile_hit_rate", "add_arguments", "run"]

log = logging.getLogger(__name__)


def run_scene_benchmark(
    n_scenes: int = 20,
    seed: int = 0,
    width: int = 640,
    height: int = 480,
    library: Any | None = None,
    progress: bool = True,
    print_report: bool = True,
) -> dict[str, Any]:
    """Time ``n_scenes`` controlled-visibility scenes and return the medians (seconds).

    Args:
        n_scenes: scenes to time (after one untimed warm-up scene that builds the renderer).
        seed: scene ``i`` uses seed ``seed + i`` and decile ``i % 10``.
        width, height: image size.
        library: an ``ObjectLibrary`` (default: the built-in one).
        progress: show a tqdm bar.
        print_report: print the summary table.

    Returns a dict with ``median_<stage>_s`` for physics, search, renders, final_renders and
    total, ``ratio_total_to_unavoidable``, ``hit_rate`` (bands met), ``failures`` and per-scene rows.
    """
    from sim_scenes.errors import OcclusionRequestError
    from sim_scenes.objects import ObjectLibrary
    from sim_scenes.occlusion import DECILES
    from sim_scenes.scene import SceneConfig, SceneGenerator

    if n_scenes < 1:
        raise ValueError(f"n_scenes={n_scenes}: time at least one scene")
    library = library or ObjectLibrary.default()
    library.prepare(progress=progress)  # one-off loads and decompositions are not scene time
    rows: list[dict[str, Any]] = []
    failures = 0
    with SceneGenerator(library) as generator:
        t0 = time.perf_counter()
        base = SceneConfig(width=width, height=height, distractors=4, occluders=3)
        try:
            generator.generate(base.replace(seed=seed + 1_000_000, visibility=DECILES[5]))
        except OcclusionRequestError:
            pass  # warm-up only builds caches and the renderer
        setup_s = time.perf_counter() - t0
        for i in tqdm(range(n_scenes), desc="scenes", disable=not progress):
            band = DECILES[i % len(DECILES)]
            config = base.replace(seed=seed + i, visibility=band)
            try:
                frame = generator.generate(config)
                met = True
                n_objects = len(frame.instances)
                tries = int(frame.meta["tries"])
            except OcclusionRequestError as exc:
                log.warning("scene %d: %s", i, exc)
                failures += 1
                met, n_objects, tries = False, 0, config.max_tries
            rows.append({"seed": config.seed, "band": list(band), "met": met, "objects": n_objects, "tries": tries,
                         **{k: float(v) for k, v in generator.last_timings_s.items()}})
    ok = [r for r in rows if r["met"]] or rows
    medians = {f"median_{k}_s": float(np.median([r[k] for r in ok])) for k in ("physics", "search", "renders", "final_renders", "total")}
    result = {
        "n_scenes": n_scenes,
        "width": width,
        "height": height,
        **medians,
        "ratio_total_to_unavoidable": medians["median_total_s"] / medians["median_final_renders_s"],
        "hit_rate": sum(r["met"] for r in rows) / len(rows),
        "failures": failures,
        "mean_objects": float(np.mean([r["objects"] for r in ok])),
        "mean_tries": float(np.mean([r["tries"] for r in ok])),
        "setup_s": setup_s,
        "load_average": list(os.getloadavg()),
        "cpu_count": os.cpu_count(),
        "rows": rows,
    }
    if print_report:
        _print(result)
    return result


def run_decile_hit_rate(
    per_decile: int = 20,
    seed: int = 10000,
    library: Any | None = None,
    progress: bool = True,
    print_report: bool = True,
    **config: Any,
) -> dict[str, Any]:
    """Request ``per_decile`` scenes for each visibility decile and count the bands met.

    Scene ``s`` of decile ``d`` uses seed ``seed + 100 * d + s``; ``config`` overrides
    ``SceneConfig`` fields (e.g. ``target_split="train"``). A request counts as met when the
    generator returns a frame whose target's visib_fract is in the band (it raises otherwise).
    Returns ``{"per_decile": {"[lo, hi)": rate}, "overall": rate, "removed_clutter_rate",
    "mean_objects", "mean_tries"}``.
    """
    from sim_scenes.errors import OcclusionRequestError
    from sim_scenes.objects import ObjectLibrary
    from sim_scenes.occlusion import DECILES, in_band
    from sim_scenes.scene import SceneConfig, SceneGenerator

    library = library or ObjectLibrary.default()
    library.prepare(progress=progress)
    rates: dict[str, float] = {}
    removed, tries, objects = [], [], []
    with SceneGenerator(library) as generator:
        bar = tqdm(total=per_decile * len(DECILES), desc="requests", disable=not progress)
        for d, band in enumerate(DECILES):
            met = 0
            for s in range(per_decile):
                try:
                    frame = generator.generate(SceneConfig(seed=seed + 100 * d + s, visibility=band, **config))
                except OcclusionRequestError as exc:
                    log.warning("decile %s seed %d: %s", band, seed + 100 * d + s, exc)
                else:
                    target = frame.target
                    assert target is not None  # the generator always names its occlusion target
                    met += in_band(target.visib_fract, band)
                    removed.append(bool(frame.meta["removed_clutter"]))
                    tries.append(frame.meta["tries"])
                    objects.append(len(frame.instances))
                bar.update(1)
            rates[f"[{band[0]:.1f}, {band[1]:.1f}{']' if band[1] >= 1.0 else ')'}"] = met / per_decile
        bar.close()
    result: dict[str, Any] = {
        "per_decile": rates,
        "overall": float(np.mean(list(rates.values()))),
        "removed_clutter_rate": float(np.mean(removed)) if removed else 0.0,
        "mean_objects": float(np.mean(objects)) if objects else 0.0,
        "mean_tries": float(np.mean(tries)) if tries else 0.0,
    }
    if print_report:
        print(f"decile hit rate, {per_decile} requests per decile:")
        for label, rate in rates.items():
            print(f"  {label}  {100 * rate:5.1f} %")
        print(f"  overall     {100 * result['overall']:5.1f} %  (mean {result['mean_tries']:.2f} tries, "
              f"{result['mean_objects']:.2f} objects; clutter removed from the corridor in "
              f"{100 * result['removed_clutter_rate']:.0f} % of scenes)")
    return result


def _print(r: dict[str, Any]) -> None:
    print(f"scene benchmark: {r['n_scenes']} controlled-visibility scenes, {r['width']}x{r['height']}, "
          f"{r['mean_objects']:.1f} objects, {r['mean_tries']:.2f} tries on average")
    print(f"  median total          {1000 * r['median_total_s']:7.1f} ms")
    print(f"    physics             {1000 * r['median_physics_s']:7.1f} ms")
    print(f"    occlusion search    {1000 * r['median_search_s']:7.1f} ms")
    print(f"    full renders        {1000 * r['median_renders_s']:7.1f} ms  (all tries)")
    print(f"    unavoidable renders {1000 * r['median_final_renders_s']:7.1f} ms  (RGB-D + segmentation + amodal masks, one pass)")
    print(f"  total / unavoidable   {r['ratio_total_to_unavoidable']:7.2f} x")
    print(f"  bands met             {100 * r['hit_rate']:6.1f} %  ({r['failures']} failures)")
    load = ", ".join(f"{v:.1f}" for v in r["load_average"])
    print(f"  machine: {r['cpu_count']} CPUs, load average {load}; one-off setup {r['setup_s']:.1f} s")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``waldo-bench bench scenes``."""
    parser.add_argument("--scenes", type=int, default=20, help="scenes to time (default 20)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--hit-rate", type=int, default=0, metavar="N",
                        help="instead of timing, request N scenes per visibility decile and report the bands met")


def run(args: argparse.Namespace) -> int:
    """``waldo-bench bench scenes``: time scenes, or with ``--hit-rate`` count the bands met."""
    from tasks.errors import TasksError

    if args.hit_rate < 0 or (not args.hit_rate and args.scenes < 1):
        raise TasksError(f"--scenes {args.scenes} --hit-rate {args.hit_rate}: time at least 1 scene, or request N >= 1 per decile")
    if args.hit_rate:
        run_decile_hit_rate(args.hit_rate, seed=10000 + args.seed, width=args.width, height=args.height)
    else:
        run_scene_benchmark(args.scenes, args.seed, args.width, args.height)
    return 0


if __name__ == "__main__":
    from bench.options import run_as_script

    run_as_script("scenes")
