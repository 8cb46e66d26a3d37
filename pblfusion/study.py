"""``python -m pblfusion.study``: the paper's whole experiment in one reproducible command.

    python -m pblfusion.study --out study                       # 12 trials, 4 conditions, 2 local workers
    python -m pblfusion.study --out study -- hydra/launcher=submitit_slurm hydra.launcher.partition=cpu

1. simulates a cohort (``--per-population`` trials of each population: typical, stroke, prosthesis);
2. fits every trial in video and fusion mode, with and without occlusion of the sensorised leg, as
   ONE Hydra multirun of ``python -m pblfusion.fit`` (default launcher: joblib with ``--jobs``
   workers; anything after ``--`` is passed to that multirun, e.g. a SLURM launcher via submitit);
3. evaluates the run directories (``python -m pblfusion.evaluate``): Tables I-II, Fig. 3-4.

Every stage is idempotent: existing trials are kept, finished fits are skipped (their summary.json
says "ok"), interrupted fits resume from their checkpoint, failed fits are listed by the evaluation.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

POPULATIONS = ("typical", "stroke", "prosthesis")


def _run(cmd: list[str]) -> None:
    print("+ " + " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def simulate_cohort(trials_dir: Path, per_population: int, duration_s: float, seed: int) -> list[str]:
    names = []
    for p, pop in enumerate(POPULATIONS):
        first = p * per_population
        _run([sys.executable, "-m", "pblfusion.simulate", f"out={trials_dir}", f"n_trials={per_population}",
              f"first_index={first}", f"sim/population={pop}", f"duration_s={duration_s}", f"seed={seed}",
              f"hydra.run.dir={trials_dir}/.simulate/{pop}"])
    for d in sorted(trials_dir.iterdir()):
        if (d / "trial.yaml").exists():
            names.append(d.name)
    return names


def fit_command(trials_dir: Path, fits_dir: Path, names: list[str], *, modes: str, experiments: str,
                steps: int | None, jobs: int, extra: list[str]) -> list[str]:
    launcher_given = any(a.startswith("hydra/launcher=") for a in extra)
    cmd = [sys.executable, "-m", "pblfusion.fit", "-m",
           f"trial.root={trials_dir}", "trial.name=" + ",".join(names),
           f"fit.mode={modes}", f"experiment={experiments}",
           "fit.progress=false", "fit.threads=1",
           f"hydra.sweep.dir={fits_dir}", "hydra.sweep.subdir=${trial.name}/${fit.mode}_${experiment.name}"]
    if steps is not None:
        cmd.append(f"fit.steps={steps}")
    if not launcher_given:
        cmd += ["hydra/launcher=joblib", f"hydra.launcher.n_jobs={jobs}"]
    return cmd + extra


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="study directory (trials/, fits/, evaluation/)")
    ap.add_argument("--per-population", type=int, default=4, help="simulated trials per population (default 4)")
    ap.add_argument("--duration", type=float, default=10.0, help="seconds of video per trial (default 10)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=None, help="fit.steps (default: the fit's default)")
    ap.add_argument("--modes", default="video,fusion")
    ap.add_argument("--experiments", default="none,occlusion")
    ap.add_argument("--jobs", type=int, default=2, help="local parallel fits (joblib launcher)")
    a = ap.parse_args(argv)
    out = a.out.resolve()
    trials_dir, fits_dir = out / "trials", out / "fits"
    trials_dir.mkdir(parents=True, exist_ok=True)
    names = simulate_cohort(trials_dir, a.per_population, a.duration, a.seed)
    _run(fit_command(trials_dir, fits_dir, names, modes=a.modes, experiments=a.experiments, steps=a.steps,
                     jobs=a.jobs, extra=extra))
    _run([sys.executable, "-m", "pblfusion.evaluate", str(fits_dir), "--out", str(out / "evaluation")])
    print(f"study written to {out}: tables in {out / 'evaluation' / 'tables.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
