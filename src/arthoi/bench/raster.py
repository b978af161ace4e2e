"""``arthoi bench raster``: speed and memory of the Gaussian rasteriser on CPU.

Each configuration (image size x number of Gaussians x fast/reference) runs in a fresh
subprocess, so its peak memory is the process's peak RSS minus its RSS after imports and scene
set-up (a torch-agnostic measure: tracemalloc does not see torch's allocations). Timings are the
median of repeated runs after a warm-up. The dense reference runs only where it fits in memory
and time (up to 256^2 x 20k pixel-Gaussian pairs; its forward+backward runs once, it takes
minutes); elsewhere the ratio is 'n/a'.
"""

from __future__ import annotations

import json
import math
import os
import resource
import statistics
import subprocess
import sys
import time

import torch

from arthoi.geometry import quat_from_matrix

SIZES = (256, 512)
COUNTS = (5_000, 20_000, 100_000)
# The dense reference costs ~100 ns per pixel-Gaussian pair for forward+backward on this CPU,
# so it runs up to 256^2 x 20k pairs (about two minutes each); larger cases print 'n/a'.
_REF_MAX_PAIRS = 256 * 256 * 20_000


def make_bench_scene(n: int, size: int, seed: int = 0, dtype=torch.float32) -> dict:
    """A 3DGS-like object: n flat Gaussians on the surface of a 1 m cube 2 m in front of the
    camera, turned to show three faces (about half the frame), scales of a few mm to cm.

    Returns keyword arguments for :func:`arthoi.render.rasterize_gaussians` (square image of
    side ``size``; world frame = cube frame, the camera looks along +z at the cube centre).
    """
    g = torch.Generator().manual_seed(seed)
    face = torch.randint(0, 6, (n,), generator=g)
    uv = torch.rand(n, 2, generator=g) - 0.5  # on a unit face
    axis, sign = face // 2, (face % 2) * 2.0 - 1.0
    # Local frame per face: normal e_axis, tangents e_{axis+1}, e_{axis+2}.
    eye = torch.eye(3)
    nrm, t1, t2 = eye[axis] * sign[:, None], eye[(axis + 1) % 3], eye[(axis + 2) % 3]
    pts = 0.5 * nrm + uv[:, :1] * t1 + uv[:, 1:] * t2
    # Turn the cube (yaw 35 deg, pitch 25 deg) and put it 2 m ahead.
    a, b = math.radians(35), math.radians(25)
    Ry = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    Rx = torch.tensor([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]])
    Rc = Rx @ Ry
    means = pts @ Rc.T + torch.tensor([0.0, 0.0, 2.0])
    # Gaussian axes: (t1, t2, normal) turned by a random in-plane angle, then by the cube.
    th = torch.rand(n, generator=g) * 2 * math.pi
    c, s = torch.cos(th)[:, None], torch.sin(th)[:, None]
    R = torch.stack([c * t1 + s * t2, -s * t1 + c * t2, nrm], dim=-1)
    R = Rc @ R
    R = R * torch.det(R)[:, None, None].sign()  # proper rotations only
    quats = torch.from_numpy(quat_from_matrix(R.double().numpy())).float()
    spacing = math.sqrt(6.0 / n)  # cube area / n
    scales = torch.empty(n, 3)
    scales[:, :2] = spacing * 0.6 * torch.exp(0.35 * torch.randn(n, 2, generator=g))
    scales[:, 2] = 0.1 * scales[:, :2].min(1).values  # flat, as trained surfels are
    opac = 0.4 + 0.6 * torch.rand(n, generator=g)
    colors = (0.3 + 0.4 * torch.rand(6, 3, generator=g))[face] \
        + 0.1 * torch.randn(n, 3, generator=g)
    f = 0.9 * size
    K = torch.tensor([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])
    out = dict(means=means, quats=quats, scales=scales, opacities=opac,
               colors=colors.clamp(0, 1), K=K, T_cw=torch.eye(4), width=size, height=size)
    return {k: v.to(dtype) if isinstance(v, torch.Tensor) else v for k, v in out.items()}


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20


def _median_ms(fn, min_reps: int, budget_s: float) -> float:
    times = []
    t_end = time.perf_counter() + budget_s
    while len(times) < min_reps or (time.perf_counter() < t_end and len(times) < 15):
        t0 = time.perf_counter()
        fn()
        times.append(1e3 * (time.perf_counter() - t0))
    return statistics.median(times)


def _run_config(size: int, n: int, which: str, threads: int | None = None) -> dict:
    """Time forward and forward+backward of one configuration in this process (a fresh one:
    ``threads`` sets torch's intra-op thread count for the whole process)."""
    from arthoi.render import rasterize_gaussians, rasterize_gaussians_reference

    if threads:
        torch.set_num_threads(threads)

    render = rasterize_gaussians if which == "fast" else rasterize_gaussians_reference
    sc = make_bench_scene(n, size)
    params = {k: sc[k].requires_grad_() for k in ("means", "quats", "scales", "opacities",
                                                 "colors")}
    sc["T_cw"].requires_grad_()
    bg = torch.tensor([0.1, 0.1, 0.1])

    def fwd():
        with torch.no_grad():
            return render(**sc, background=bg)

    def fwd_bwd():
        out = render(**sc, background=bg)
        (out.rgb.mean() + out.alpha.mean() + 0.1 * out.depth.mean()).backward()
        for p in (*params.values(), sc["T_cw"]):
            p.grad = None

    base = _rss_mb()
    if which == "fast":
        with torch.no_grad():
            alpha = render(**sc, background=bg).alpha
        fwd_bwd()  # warm-up
        t_f = _median_ms(fwd, 5, 2.0)
        t_fb = _median_ms(fwd_bwd, 5, 3.0)
        cover = float((alpha > 0.5).float().mean())
    else:  # minutes per call: one forward+backward, no warm-up (nothing to warm)
        t_f, t_fb, cover = None, _median_ms(fwd_bwd, 1, 0.0), None
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB -> MiB (Linux)
    return dict(size=size, n=n, which=which, threads=torch.get_num_threads(), forward_ms=t_f,
                forward_backward_ms=t_fb, peak_mem_mb=peak - base, coverage=cover)


def _run_in_subprocess(size: int, n: int, which: str, threads: int | None = None) -> dict:
    code = ("import json, sys; from arthoi.bench.raster import _run_config; "
            f"print(json.dumps(_run_config({size}, {n}, {which!r}, {threads!r})))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if res.returncode != 0:
        return dict(size=size, n=n, which=which, error=res.stderr.strip().splitlines()[-1:])
    return json.loads(res.stdout.strip().splitlines()[-1])


def run_raster_bench(json_path: str | None = None) -> int:
    """Print the benchmark table (and write JSON to ``json_path`` if given); returns 0."""
    load = os.getloadavg()[0]
    nt = torch.get_num_threads()
    print(f"arthoi bench raster: torch {torch.__version__}, float32, CPU, default {nt} threads; "
          f"load average {load:.2f} at start (other processes slow the timings)")
    print("scene: N flat Gaussians on a 1 m cube 2 m ahead; loss = mean(rgb) + mean(alpha) + "
          "0.1 mean(depth); gradients w.r.t. means, quats, scales, opacities, colors, T_cw")
    print("ms: median after warm-up (the reference: one run); MB: peak RSS minus RSS after set-up, "
          "fresh process per configuration; cover: pixels with alpha > 0.5")
    print(f"{nt}T: torch's default threads; 1T: torch.set_num_threads(1), steadier when other "
          "processes load the CPU. speed-up: reference / fast, both 1T, same run")
    print(f"{'size':>7} {'N':>7} {'cover':>5} | {f'{nt}T fwd':>7} {f'{nt}T f+b':>8} {'MB':>5} | "
          f"{'1T fwd':>7} {'1T f+b':>8} {'MB':>5} | {'ref 1T f+b':>11} {'ref MB':>7} "
          f"{'speed-up':>8}")
    rows = []
    nan = float("nan")
    for size in SIZES:
        for n in COUNTS:
            fast = _run_in_subprocess(size, n, "fast")
            fast1 = _run_in_subprocess(size, n, "fast", threads=1)
            ref = (_run_in_subprocess(size, n, "reference", threads=1)
                   if size * size * n <= _REF_MAX_PAIRS else None)
            row = dict(size=size, n=n, fast=fast, fast_1_thread=fast1, reference_1_thread=ref)
            ok_ref = ref is not None and "error" not in ref and "error" not in fast1
            ratio = ref["forward_backward_ms"] / fast1["forward_backward_ms"] if ok_ref else None
            row["speedup_forward_backward_1_thread"] = ratio
            rows.append(row)
            cells = []
            for r in (fast, fast1):
                cells.append(f"{r.get('forward_ms') or nan:>7.1f} "
                             f"{r.get('forward_backward_ms') or nan:>8.1f} "
                             f"{r.get('peak_mem_mb') or nan:>5.0f}")
            cells.append(f"{ref['forward_backward_ms']:>11.0f} {ref['peak_mem_mb']:>7.0f} "
                         f"{ratio:>7.0f}x" if ok_ref else f"{'n/a':>11} {'n/a':>7} {'n/a':>8}")
            cover = fast1.get("coverage") or nan
            print(f"{size:>4}^2 {n:>7} {cover:>5.2f} | " + " | ".join(cells), flush=True)
            for r in (fast, fast1, ref):
                if r is not None and "error" in r:
                    print(f"  {r['which']} failed: {r['error']}", flush=True)
    if json_path:
        with open(json_path, "w") as f:
            json.dump(dict(torch=torch.__version__, default_threads=nt, load_average_start=load,
                           load_average_end=os.getloadavg()[0], rows=rows), f, indent=2)
        print(f"wrote {json_path}")
    return 0
