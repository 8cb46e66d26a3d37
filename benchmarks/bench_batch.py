"""Many trials at once: steps/s per trial of a batch (fit.session=batch) against the same trials stepped
one after another, in one process, measured in alternating blocks (same machine load).

    PYTHONPATH=. python benchmarks/bench_batch.py --trials DIR [DIR ...] [--sizes 1 4 12] [--rounds 6] [--block 5]
        [--mode fusion] [--samples 500]

For each batch size B the first B trials get two sets of Fitters (``fit.steps=1500``, fit.threads=1,
the given fit.mode; in fusion mode the sensors are joined first, closed-form calibration outside the
timing, so every step has every stream): "separate" steps each Fitter in turn (Fitter.one_step, what
fit.session=separate does per step), "batch" steps them together (BatchFitter.one_step). Blocks of
``--block`` steps alternate between the two, ``--rounds`` blocks each; prints the medians of the
blocks' steps/s per trial (B x steps / wall) and the ratio. Asserts nothing about time.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from pblfusion.batch import BatchFitter
from pblfusion.body import BodyModel
from pblfusion.config import register
from pblfusion.fit import Fitter
from pblfusion.trial import load_trial

ROOT = Path(__file__).resolve().parents[1]


def make_cfg(*overrides: str):
    register()
    with initialize_config_dir(config_dir=str(ROOT / "pblfusion" / "conf"), version_base="1.3"):
        return OmegaConf.to_object(compose("fit", overrides=list(overrides)))


def fitters(trials, cfg, tmp: Path, body, tag: str) -> list[Fitter]:
    out = []
    for k, t in enumerate(trials):
        f = Fitter(t, cfg, tmp / f"{tag}{k}", body)
        f.step = f.calib_start_step
        f._maybe_start_calibration()  # sensors on (fusion): every stream in every timed step
        out.append(f)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", nargs="+", required=True, type=Path)
    ap.add_argument("--sizes", nargs="+", type=int, default=[1, 4, 12])
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--block", type=int, default=5)
    ap.add_argument("--mode", default="fusion")
    ap.add_argument("--samples", type=int, default=500)
    a = ap.parse_args()
    torch.set_num_threads(1)
    body = BodyModel.load()
    trials = [load_trial(p) for p in a.trials]
    cfg = make_cfg("fit.steps=1500", f"fit.mode={a.mode}", "fit.threads=1", "fit.progress=false",
                   f"fit.samples_per_stream={a.samples}")
    print(f"{len(trials)} trials ({', '.join(f'{t.t1 - t.t0:.1f}' for t in trials[:3])} ... s), mode {a.mode}, "
          f"{a.samples} samples per stream, {a.rounds} blocks of {a.block} steps each, 1 thread")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for B in a.sizes:
            sub = trials[:B]
            sep = fitters(sub, cfg, Path(tmp), body, f"s{B}_")
            bf = BatchFitter(fitters(sub, cfg, Path(tmp), body, f"b{B}_"))
            for f in sep:   # one untimed step each (first-call costs)
                f.one_step()
            bf.one_step()
            r_sep, r_bat = [], []
            for _ in range(a.rounds):
                t = time.perf_counter()
                for _ in range(a.block):
                    for f in sep:
                        f.one_step()
                r_sep.append(B * a.block / (time.perf_counter() - t))
                t = time.perf_counter()
                for _ in range(a.block):
                    bf.one_step()
                r_bat.append(B * a.block / (time.perf_counter() - t))
            s, b = statistics.median(r_sep), statistics.median(r_bat)
            ratio = statistics.median(y / x for x, y in zip(r_sep, r_bat))
            rows.append((B, s, b, ratio))
            print(f"B={B:2d}: separate {s:6.2f} steps/s per trial, batch {b:6.2f} steps/s per trial, "
                  f"batch/separate {b / s:.2f}x (median of per-round ratios {ratio:.2f}x)", flush=True)
    print("\n| trials | separate (steps/s per trial) | batch (steps/s per trial) | batch / separate |")
    print("|---|---|---|---|")
    for B, s, b, ratio in rows:
        print(f"| {B} | {s:.2f} | {b:.2f} | {b / s:.2f}x |")


if __name__ == "__main__":
    main()
