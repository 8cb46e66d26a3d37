"""Forward and forward+backward time of pblfusion's kernel vs pytorch-kinematics' FK, same run.

    python benchmarks/bench_kinematics.py [--batches 500 2000] [--repeats 30] [--threads 2]

Prints medians (ms) and the ratio pk / ours measured in the same process. "ours" returns keypoints,
segment rotations and, for the "+w" rows, segment angular velocities; the backward pass of every row
reaches q (and, for ours, qdot, scale and marker offsets, which pk cannot differentiate).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from pblfusion.body import BodyModel


def bench(fn, repeats: int, warmup: int = 5) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batches", type=int, nargs="+", default=[500, 2000])
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    body = BodyModel.load()
    chain = body.pk_chain.to(dtype=torch.float32)
    names = chain.get_joint_parameter_names()
    perm = [body.coordinate_names.index(n) for n in names]
    r = body.coordinate_ranges.float()
    rows = []
    for B in a.batches:
        g = torch.Generator().manual_seed(0)
        q = r[:, 0] + (r[:, 1] - r[:, 0]) * torch.rand(B, 40, generator=g)
        qdot = torch.randn(B, 40, generator=g)
        scale = torch.ones(8, requires_grad=True)
        off = torch.zeros(87, 3, requires_grad=True)

        def ours_fwd():
            with torch.no_grad():
                body(q, qdot)

        def ours_fb():
            qq = q.detach().requires_grad_()
            qd = qdot.detach().requires_grad_()
            k = body(qq, qd, scale, off)
            (k.keypoints.square().sum() + k.segment_rotations.sum()
             + k.segment_angular_velocity.square().sum()).backward()

        def ours_fb_now():
            qq = q.detach().requires_grad_()
            k = body(qq, None, scale, off)
            (k.keypoints.square().sum() + k.segment_rotations.sum()).backward()

        th = q[:, perm].contiguous()

        def pk_fwd():
            with torch.no_grad():
                chain.forward_kinematics_tensor(th)

        def pk_fb(analytical: bool):
            def f():
                t = th.detach().requires_grad_()
                T = chain.forward_kinematics_tensor(t, analytical_grad=analytical)
                (T[..., :3, 3].square().sum() + T[..., :3, :3].sum()).backward()
            return f

        res = {
            "ours fwd (+w)": bench(ours_fwd, a.repeats),
            "ours fwd+bwd (+w)": bench(ours_fb, a.repeats),
            "ours fwd+bwd (no w)": bench(ours_fb_now, a.repeats),
            "pk fwd": bench(pk_fwd, a.repeats),
            "pk fwd+bwd (analytical)": bench(pk_fb(True), a.repeats),
            "pk fwd+bwd (autograd)": bench(pk_fb(False), a.repeats),
        }
        rows.append((B, res))

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, float32, median of {a.repeats}")
    print(f"{'batch':>6} {'case':<26} {'ms':>8}")
    for B, res in rows:
        for k, v in res.items():
            print(f"{B:>6} {k:<26} {v:8.2f}")
        fb = res["ours fwd+bwd (+w)"]
        print(f"{B:>6} {'ratio pk(analytical)/ours':<26} {res['pk fwd+bwd (analytical)'] / fb:8.2f}x  (fwd+bwd)")
        print(f"{B:>6} {'ratio pk(autograd)/ours':<26} {res['pk fwd+bwd (autograd)'] / fb:8.2f}x  (fwd+bwd)")
        print(f"{B:>6} {'ratio pk/ours forward':<26} {res['pk fwd'] / res['ours fwd (+w)']:8.2f}x")


if __name__ == "__main__":
    main()
