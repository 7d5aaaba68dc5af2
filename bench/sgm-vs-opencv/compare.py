#!/usr/bin/env python3
"""Our classical engine (`s2m2 infer --local --engine sgm`) against OpenCV's
StereoSGBM on Middlebury 2014 Motorcycle (quarter size), plus speed and peak
memory on bicubic upscales to 1216x1024 and 2448x2048. See README.md.

Every timed configuration runs in its own child process (this script with
`opencv-child`, or the s2m2 binary), so its peak RSS is its own (os.wait4).
"""

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
MODES = ["SGBM", "HH", "SGBM_3WAY", "HH4"]
BLOCK = 5
# (name, width, height, disparities); None = the data as shipped.
SIZES = [("motorcycle", None, None, 80), ("1216x1024", 1216, 1024, 160), ("2448x2048", 2448, 2048, 256)]


# ---------------------------------------------------------------- PFM
def read_pfm(path):
    """A PFM as float32, top row first (files store rows bottom-to-top)."""
    data = Path(path).read_bytes()
    tokens, pos = [], 0
    while len(tokens) < 4:  # magic, width, height, scale
        while data[pos : pos + 1].isspace():
            pos += 1
        end = pos
        while not data[end : end + 1].isspace():
            end += 1
        tokens.append(data[pos:end].decode())
        pos = end
    magic, w, h, scale = tokens[0], int(tokens[1]), int(tokens[2]), float(tokens[3])
    channels = {"Pf": 1, "PF": 3}[magic]
    dtype = "<f4" if scale < 0 else ">f4"
    pix = np.frombuffer(data, dtype, w * h * channels, pos + 1)  # one whitespace byte ends the header
    return np.flipud(pix.reshape(h, w, channels)[:, :, 0]).astype(np.float32)


def write_pfm(path, img):
    img = np.asarray(img, "<f4")
    h, w = img.shape
    Path(path).write_bytes(f"Pf\n{w} {h}\n-1\n".encode() + np.flipud(img).tobytes())


# ------------------------------------------------------------ metrics
def metrics(disp, gt):
    """EPE over estimated pixels; bad-k (%) and density (%) over all pixels
    with finite GT > 0, holes (non-finite or negative estimates) count as bad."""
    valid = np.isfinite(gt) & (gt > 0)
    est = valid & np.isfinite(disp) & (disp >= 0)
    err = np.where(est, np.abs(np.where(est, disp, 0) - np.where(valid, gt, 0)), np.inf)[valid]
    n = valid.sum()
    out = {"epe": float(err[np.isfinite(err)].mean()) if est.any() else None}
    for k in (1, 2, 4):
        out[f"bad{k}"] = float(100.0 * (err > k).sum() / n)
    out["density"] = float(100.0 * est.sum() / n)
    e = err[np.isfinite(err)]
    out["bad2_est"] = float(100.0 * (e > 2).mean()) if len(e) else None
    return out


def sparsification(disp, conf, gt, fractions):
    """bad-2 (%) of the kept pixels when keeping the most confident fraction,
    and the oracle (keep the lowest true error first). Ties in confidence
    are broken by a fixed-seed random order, not by raster position."""
    valid = np.isfinite(gt) & (gt > 0)
    d, c, g = disp[valid], conf[valid], gt[valid]
    err = np.where(np.isfinite(d) & (d >= 0), np.abs(d - g), np.inf)
    c = np.where(np.isfinite(c), c, -np.inf)
    bad = err > 2
    tie = np.random.default_rng(0).random(len(c))
    by_conf = np.lexsort((tie, -c))
    by_err = np.lexsort((tie, err))
    curve, oracle = [], []
    for f in fractions:
        k = max(1, int(round(f * len(c))))
        curve.append(float(100 * bad[by_conf[:k]].mean()))
        oracle.append(float(100 * bad[by_err[:k]].mean()))
    return curve, oracle


# -------------------------------------------------- child processes
def run_child(cmd):
    """Runs cmd; returns (wall seconds, peak RSS in MiB, stdout)."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # Read output before reaping, else a full pipe deadlocks the child.
    out, err = p.stdout.read(), p.stderr.read()
    _, status, usage = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode != 0:
        sys.exit(f"failed ({p.returncode}): {' '.join(map(str, cmd))}\n{err[-3000:]}")
    return wall, usage.ru_maxrss / 1024.0, out


def opencv_child(a):
    """Child mode: time `compute` only, print JSON, save the last disparity."""
    cv2.setNumThreads(a.threads)
    left, right = cv2.imread(a.left), cv2.imread(a.right)
    out = {"threads_reported": cv2.getNumThreads()}
    if a.mode != "none":  # "none": the process's baseline RSS (python + cv2 + images)
        cn = left.shape[2]
        sgbm = cv2.StereoSGBM_create(
            minDisparity=0, numDisparities=a.ndisp, blockSize=BLOCK,
            P1=8 * cn * BLOCK**2, P2=32 * cn * BLOCK**2, disp12MaxDiff=1,
            uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
            mode=getattr(cv2, "STEREO_SGBM_MODE_" + a.mode))
        raw = sgbm.compute(left, right)  # warm-up
        times = []
        for _ in range(a.runs):
            t0 = time.perf_counter()
            raw = sgbm.compute(left, right)
            times.append(time.perf_counter() - t0)
        out["times_ms"] = [1000 * t for t in times]
        if a.save:
            np.save(a.save, raw)
    print(json.dumps(out))


def bench_opencv(runs, left, right, ndisp, mode, threads, work):
    save = work / f"opencv_{mode}_{threads}_{ndisp}.npy"
    cmd = [sys.executable, __file__, "opencv-child", "--left", str(left), "--right", str(right),
           "--ndisp", str(ndisp), "--mode", mode, "--threads", str(threads),
           "--runs", str(runs), "--save", str(save)]
    _, rss, out = run_child(cmd)
    res = json.loads(out)
    raw = np.load(save) if mode != "none" else None
    disp = None if raw is None else np.where(raw >= 0, raw.astype(np.float32) / 16.0, np.nan)
    return res, rss, disp


def ours_supports_engine(binary):
    r = subprocess.run([binary, "infer", "--help"], capture_output=True, text=True)
    return r.returncode == 0 and "--engine" in r.stdout


def bench_ours(args, runs, left, right, ndisp, threads, paths, work):
    d = work / f"ours_{threads}_{ndisp}_{paths}_disp.pfm"
    c = work / f"ours_{threads}_{ndisp}_{paths}_conf.pfm"
    cmd = [args.bin, "infer", "--local", "--engine", "sgm", "--max-disparity", str(ndisp),
           "--left", str(left), "--right", str(right), "--out-disparity", str(d),
           "--out-confidence", str(c), "--threads", str(threads), "--paths", str(paths)]
    run_child(cmd)  # warm-up (page cache)
    walls, rsss = [], []
    for _ in range(runs):
        wall, rss, _ = run_child(cmd)
        walls.append(1000 * wall)
        rsss.append(rss)
    return walls, max(rsss), read_pfm(d), read_pfm(c)


# --------------------------------------------------------------- main
def machine():
    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?")
    flags = next((l for l in open("/proc/cpuinfo") if l.startswith("flags")), "")
    return {"cpu": cpu, "avx512f": " avx512f" in flags, "cores": os.cpu_count(),
            "opencv": cv2.__version__, "numpy": np.__version__, "python": platform.python_version(),
            "loadavg_start": os.getloadavg()}


def fmt(v, p=2):
    return "—" if v is None else f"{v:.{p}f}"


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "target" / "sgm-bench")
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--bin", default=str(ROOT / "target" / "release" / "s2m2"))
    ap.add_argument("--runs", type=int, default=7, help="timed runs per configuration (median reported)")
    ap.add_argument("--large-runs", type=int, default=3, help="timed runs at the two large sizes")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--large-modes", default="SGBM,SGBM_3WAY", help="OpenCV modes at the two large sizes")
    ap.add_argument("--no-large", action="store_true", help="only the Motorcycle size")
    ap.add_argument("--opencv-only", action="store_true", help="skip our engine")
    ap.add_argument("--paths", default="8,5,3", help="our engine's path sets (--paths); the "
                    "sparsification curve is drawn for 5 (the default) when it is among them")
    ap.add_argument("--ours-maps", nargs=2, metavar=("DISP.pfm", "CONF.pfm"),
                    help="score these maps as ours instead of running the binary (untimed; for testing)")
    args = ap.parse_args()
    threads = [int(t) for t in args.threads.split(",")]
    out, work = args.out, args.out / "work"
    work.mkdir(parents=True, exist_ok=True)

    ours = not args.opencv_only and not args.ours_maps
    if ours and not (os.access(args.bin, os.X_OK) and ours_supports_engine(args.bin)):
        print(f"note: {args.bin} is missing or has no --engine; running OpenCV only", file=sys.stderr)
        ours = False
    info = machine()
    res = {"machine": info, "settings": {"runs": args.runs, "large_runs": args.large_runs,
                                         "block": BLOCK, "threads": threads},
           "accuracy": [], "speed": [], "notes": []}

    gt = read_pfm(args.data / "motorcycle_disp0GT.pfm")
    ours_maps = None
    for name, w, h, ndisp in SIZES if not args.no_large else SIZES[:1]:
        if w is None:
            left, right = args.data / "motorcycle_left.png", args.data / "motorcycle_right.png"
        else:
            left, right = work / f"left_{name}.png", work / f"right_{name}.png"
            for src, dst in ((args.data / "motorcycle_left.png", left), (args.data / "motorcycle_right.png", right)):
                cv2.imwrite(str(dst), cv2.resize(cv2.imread(str(src)), (w, h), interpolation=cv2.INTER_CUBIC))
        shape = cv2.imread(str(left)).shape
        size = f"{shape[1]}x{shape[0]}"
        modes = MODES if w is None else args.large_modes.split(",")
        runs = args.runs if w is None else args.large_runs
        base = bench_opencv(runs, left, right, ndisp, "none", 1, work)[1]
        for mode in modes:
            for t in threads:
                print(f"[{size}] OpenCV {mode}, {t} thread(s)", file=sys.stderr, flush=True)
                r, rss, disp = bench_opencv(runs, left, right, ndisp, mode, t, work)
                row = {"size": size, "ndisp": ndisp, "method": f"OpenCV {mode}", "threads": t,
                       "time_ms": statistics.median(r["times_ms"]), "times_ms": r["times_ms"],
                       "timed": "compute() call", "peak_rss_mib": rss, "baseline_rss_mib": base,
                       "loadavg_1min_after": os.getloadavg()[0]}
                res["speed"].append(row)
                if w is None:
                    res["accuracy"].append({**row, **metrics(disp, gt)})
        for paths in [int(p) for p in args.paths.split(",")] if ours else []:
            for t in threads:
                print(f"[{size}] s2m2 sgm, {paths} paths, {t} thread(s)", file=sys.stderr, flush=True)
                walls, rss, disp, conf = bench_ours(args, runs, left, right, ndisp, t, paths, work)
                row = {"size": size, "ndisp": ndisp, "method": f"s2m2 sgm ({paths} paths)", "threads": t,
                       "time_ms": statistics.median(walls), "times_ms": walls,
                       "timed": "whole process", "peak_rss_mib": rss,
                       "loadavg_1min_after": os.getloadavg()[0]}
                res["speed"].append(row)
                if w is None:
                    res["accuracy"].append({**row, **metrics(disp, gt)})
                    if paths == 5 or ours_maps is None:
                        ours_maps = (disp, conf)
    if args.ours_maps:
        ours_maps = tuple(read_pfm(p) for p in args.ours_maps)
        res["accuracy"].append({"method": "ours (given maps)", "threads": None, "time_ms": None,
                                **metrics(ours_maps[0], gt)})
        res["notes"].append(f"'ours' scored from given maps {args.ours_maps}, not from the binary")
    if ours or args.ours_maps:
        fr = [round(f, 2) for f in np.arange(0.05, 1.0001, 0.05)]
        curve, oracle = sparsification(*ours_maps, gt, fr)
        res["sparsification"] = {"fractions": fr, "bad2_by_confidence": curve, "bad2_oracle": oracle,
                                 "bad2_at_50pct": curve[fr.index(0.5)]}
        plot_sparsification(fr, curve, oracle, out / "sparsification.png")
    info["loadavg_end"] = os.getloadavg()
    (out / "results.json").write_text(json.dumps(res, indent=1))
    md = report(res)
    (out / "results.md").write_text(md)
    print(md)


def plot_sparsification(fr, curve, oracle, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(fr, curve, "o-", label="s2m2 sgm, by confidence")
    ax.plot(fr, oracle, "k--", label="oracle (by true error)")
    ax.set_xlabel("fraction of GT pixels kept")
    ax.set_ylabel("bad-2 of kept pixels (%)")
    ax.set_title("Sparsification, Motorcycle (quarter size)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def report(res):
    m = res["machine"]
    lines = [
        "# s2m2 classical engine vs OpenCV StereoSGBM", "",
        f"CPU: {m['cpu']}, {m['cores']} cores, avx512f: {'yes' if m['avx512f'] else 'no'}; "
        f"OpenCV {m['opencv']}, numpy {m['numpy']}, Python {m['python']}; "
        f"load average at start {m['loadavg_start'][0]:.2f}, at end {m['loadavg_end'][0]:.2f}.", "",
        f"Times are medians of {res['settings']['runs']} runs ({res['settings']['large_runs']} at the "
        "large sizes) after one warm-up. OpenCV: the `compute` "
        "call only (cv2.setNumThreads). s2m2: the whole `s2m2 infer --local --engine sgm` process "
        "(start-up, PNG decode, PFM writes included).", "",
        "## Accuracy, Motorcycle (quarter size, 80 disparities)", "",
        "Over all pixels with finite GT > 0; holes count as bad; EPE over estimated pixels only. "
        "The last column leaves holes out (OpenCV leaves holes, our engine fills them).", "",
        "| method | threads | time ms | EPE | bad-1 % | bad-2 % | bad-4 % | density % | bad-2 % of estimated |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["accuracy"]:
        lines.append(f"| {r['method']} | {r['threads'] or '—'} | {fmt(r['time_ms'], 0)} | {fmt(r['epe'])} | "
                     f"{fmt(r['bad1'])} | {fmt(r['bad2'])} | {fmt(r['bad4'])} | {fmt(r['density'], 1)} | {fmt(r['bad2_est'])} |")
    if "sparsification" in res:
        s = res["sparsification"]
        lines += ["", "## Sparsification (our confidence)", "",
                  f"bad-2 among the 50 % most confident GT pixels: **{s['bad2_at_50pct']:.2f} %** "
                  f"(oracle {s['bad2_oracle'][s['fractions'].index(0.5)]:.2f} %). "
                  "Plot: `sparsification.png`.", "",
                  "| kept | " + " | ".join(f"{f:.2f}" for f in s["fractions"][1::2]) + " |",
                  "|---|" + "---|" * len(s["fractions"][1::2]),
                  "| by confidence | " + " | ".join(f"{v:.1f}" for v in s["bad2_by_confidence"][1::2]) + " |",
                  "| oracle | " + " | ".join(f"{v:.1f}" for v in s["bad2_oracle"][1::2]) + " |"]
    lines += ["", "## Speed and memory", "",
              "Peak RSS is the child process's maximum resident set (wait4). An OpenCV child is a Python "
              "process; its baseline (Python + cv2 + the decoded images, no matcher) is given beside it. "
              "'load after' is the 1-minute load average when the row finished (2 cores: above ~1 "
              "with 2 threads, or ~1 with 1 thread, means something else was running).", "",
              "| size | disparities | method | threads | time ms | timed | peak RSS MiB | baseline MiB | load after |",
              "|---|---|---|---|---|---|---|---|---|"]
    for r in res["speed"]:
        lines.append(f"| {r['size']} | {r['ndisp']} | {r['method']} | {r['threads']} | {r['time_ms']:.0f} | "
                     f"{r['timed']} | {r['peak_rss_mib']:.0f} | {fmt(r.get('baseline_rss_mib'), 0)} | "
                     f"{r['loadavg_1min_after']:.1f} |")
    lines += [""] + [f"Note: {n}" for n in res["notes"]]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "opencv-child":
        cp = argparse.ArgumentParser()
        for k in ("--left", "--right", "--mode", "--save"):
            cp.add_argument(k)
        for k in ("--ndisp", "--threads", "--runs"):
            cp.add_argument(k, type=int)
        opencv_child(cp.parse_args(sys.argv[2:]))
    else:
        main()
