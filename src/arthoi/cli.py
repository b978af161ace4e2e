"""The ``arthoi`` command line. It only parses arguments and wires stages together; every
error of the project's own types becomes one line on stderr and exit status 2 (``--debug``
shows the traceback)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from arthoi.errors import ArthoiError


def _cmd_generate(args: argparse.Namespace) -> int:
    from arthoi.priors.procedural.generator import generate_scene
    from arthoi.config import GenerateConfig

    cfg = GenerateConfig(frames=args.frames, size=args.size, fps=args.fps, strict=args.strict)
    t0 = time.perf_counter()
    result = generate_scene(args.prompt, Path(args.out), category=args.category, seed=args.seed,
                            config=cfg)
    print(f"scene written to {result.root} ({result.category}, {result.action}, "
          f"{cfg.frames} frames {cfg.size}x{cfg.size}, {time.perf_counter() - t0:.1f} s)")
    _print_quality(result.quality)
    return 0


def _print_quality(q: dict) -> None:
    line = (f"  hand-handle distance on contact frames <= {q['max_hand_handle_distance_m'] * 100:.1f}"
            f" cm, deepest body vertex inside the object {q['max_penetration_m'] * 100:.1f} cm")
    if not q["ok"]:
        print("arthoi: warning: motion misses the generator's tolerances "
              f"({q['contact_tolerance_m'] * 100:.0f} cm, {q['penetration_tolerance_m'] * 100:.0f} cm);"
              " see gt/meta.json", file=sys.stderr)
    print(line)


def _cmd_demo(args: argparse.Namespace) -> int:
    from arthoi.priors.procedural.generator import generate_scene
    from arthoi.config import GenerateConfig

    out = Path(args.out)
    t0 = time.perf_counter()
    result = generate_scene("Open the fridge, find what you need.", out / "scene", seed=args.seed,
                            config=GenerateConfig())
    print(f"demo scene written to {result.root} in {time.perf_counter() - t0:.1f} s")
    _print_quality(result.quality)
    print(f"  video: {result.root / 'video.mp4'}")
    print(f"  contact sheet: {result.root / 'contact_sheet.png'}")
    from arthoi.run import run_scene

    run_scene(result.root, out / "run", log=lambda m: print(f"  {m}"))
    run = out / "run"
    print(f"  articulation: {run / 'articulation.json'}; simulator files: "
          f"{run / 'object.xml'}, {run / 'object.urdf'}")
    print(f"  human motion: {run / 'human.npz'}; animated scene: {run / 'scene.glb'}; videos: "
          f"{run / 'overlay.mp4'}, {run / 'orbit.mp4'}")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from arthoi.config import load_config
    from arthoi.run import run_scene

    run_scene(args.scene, args.out, load_config(args.config), use_cache=not args.no_cache)
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from arthoi.config import load_config

    if args.what == "generate":
        from arthoi.bench.generate import run_generate_bench

        return run_generate_bench(frames=args.frames, size=args.size, seeds=args.seeds,
                                  json_path=args.json, categories=args.categories,
                                  sheets_dir=args.sheets)
    if args.what == "raster":
        from arthoi.bench.raster import run_raster_bench

        return run_raster_bench(json_path=args.json)
    if args.what == "stage1":
        from arthoi.bench.stage1 import run_stage1_bench

        return run_stage1_bench(args.suite, ablations=args.ablations, json_path=args.json,
                                categories=args.categories, scenes_dir=args.scenes,
                                config=load_config(args.config), variants=args.variants)
    if args.what == "stage2":
        from arthoi.bench.stage2 import run_stage2_bench

        return run_stage2_bench(args.suite, ablations=args.ablations, json_path=args.json,
                                scenes_dir=args.scenes, categories=args.categories,
                                object_source=args.object, config=load_config(args.config),
                                cache_dir=args.cache)
    if args.what == "perception":
        from arthoi.bench.perception import run_perception_bench

        return run_perception_bench(args.suite, json_path=args.json, scenes_dir=args.scenes)
    raise ArthoiError(f"unknown benchmark {args.what!r}")


def build_parser() -> argparse.ArgumentParser:
    from arthoi.priors.procedural.prompt import CATEGORIES

    p = argparse.ArgumentParser(prog="arthoi", description=__doc__.splitlines()[0])
    p.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    sub = p.add_subparsers(dest="command", required=True)

    g = sub.add_parser("generate", help="make a procedural scene with exact ground truth")
    g.add_argument("--prompt", required=True, help='e.g. "Open the fridge."')
    g.add_argument("--category", choices=CATEGORIES, help="override the object named in the prompt")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--frames", type=int, default=48, help="32-96")
    g.add_argument("--size", type=int, default=256, help="image side in pixels, 256-512")
    g.add_argument("--fps", type=int, default=24, help="24-30")
    g.add_argument("--out", required=True, help="scene folder to write")
    g.add_argument("--strict", action="store_true",
                   help="fail rather than write a scene that misses the motion tolerances")
    g.set_defaults(func=_cmd_generate)

    d = sub.add_parser("demo", help="the end-to-end demo, offline, on the procedural prior")
    d.add_argument("--out", default="arthoi-demo")
    d.add_argument("--seed", type=int, default=0)
    d.set_defaults(func=_cmd_demo)

    r = sub.add_parser("run", help="reconstruct a scene folder into a run folder")
    r.add_argument("scene", help="scene folder (scene.json, video, object/)")
    r.add_argument("--out", required=True, help="run folder to write (replaced when complete)")
    r.add_argument("--config", help="JSON or TOML file of config sections (see config.py)")
    r.add_argument("--no-cache", action="store_true",
                   help="recompute the observations instead of reusing the scene's priors/")
    r.set_defaults(func=_cmd_run)

    b = sub.add_parser("bench", help="benchmarks that print figures")
    b.add_argument("what", choices=["generate", "raster", "perception", "stage1", "stage2"])
    b.add_argument("--json", help="also write the results to this JSON file")
    b.add_argument("--frames", type=int, default=48)
    b.add_argument("--size", type=int, default=256)
    b.add_argument("--seeds", type=int, nargs="+", default=[0])
    b.add_argument("--categories", nargs="+", choices=CATEGORIES,
                   help="generate, stage1, stage2: only these categories")
    b.add_argument("--sheets", help="generate: copy each scene's contact sheet into this folder")
    b.add_argument("--suite", default="smoke",
                   help="perception: scene suite (smoke: one seed per category; standard: two)")
    b.add_argument("--ablations", action="store_true",
                   help="stage1: also run without binding, tracking, rendering losses; stage2: "
                        "without contact, collision, foot-sliding losses; both: the "
                        "single-stage joint optimisation")
    b.add_argument("--variants", nargs="+",
                   help="stage1 with --ablations: only these variants (full, no_binding, "
                        "no_tracking, no_rendering, joint_optimisation)")
    b.add_argument("--object", choices=["stage1", "gt"], default="stage1",
                   help="stage2: refine on Stage I's object (default) or on the ground-truth "
                        "articulation (Stage II alone)")
    b.add_argument("--scenes", help="perception, stage1, stage2: folder of the suite's generated scenes "
                                    "(default bench-scenes/SUITE; made once, then reused)")
    b.add_argument("--config", help="stage1, stage2: a config file (as for run) that every "
                                    "variant starts from")
    b.add_argument("--cache", help="stage2: keep Stage I's and the joint optimisation's "
                                   "results in this folder and reuse those whose scene, "
                                   "settings (but Stage II's) and code (but Stage II's) are "
                                   "unchanged")
    b.set_defaults(func=_cmd_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ArthoiError as exc:
        if args.debug:
            raise
        print(f"arthoi: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("arthoi: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
