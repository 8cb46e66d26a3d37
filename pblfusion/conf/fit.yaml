# python -m pblfusion.fit — fit one trial. Every value is checked against pblfusion/config.py.
defaults:
  - fit_schema
  - trajectory: spline        # spline | mlp (the paper's implicit MLP); see docs/decisions.md
  - loss: default
  - anneal: cosine            # constant | linear | cosine | step
  - optim: default
  - experiment: none          # none | occlusion
  - _self_

# trial.dir: a trial directory; null = the bundled sample (pblfusion/data/sample_trial).
# +trial=NAME merges conf/trial/NAME.yaml here.
trial:
  dir: null
  name: sample
  root: null                  # with trial.name: the trial is root/name (sweep: trial.name=a,b,c)
  dirs: []                    # several trial directories in one process: outputs in <run dir>/<trial id>/ (fit.session)

seed: 0                       # seeds the network init and the per-step random samples

fit:
  mode: fusion                # video: keypoints + reprojection + phone gyro/attitude; fusion: + IMUs
  steps: auto                 # auto: stop by the plateau rule below, at most max_steps (decisions P5, S3); or a
                              # number of optimisation steps (paper: 20,000 on a GPU; 1500 was the default before S3)
  max_steps: 3000             # steps=auto: the most steps
  auto:                       # steps=auto (docs/decisions.md P5-P6): schedules in fractions of `length` steps;
    length: 1000              # from max(calib_start, anneal_end) x length on, EMA (ema_steps) of every data
    calib_start: 0.3          # term; every check_every steps, stop when each EMA changed by < tol (relative)
    anneal_start: 0.3         # over the last `window` steps, at `patience` consecutive checks.
    anneal_end: 0.45          # calib_start/anneal_*: replace optim.calib_start, anneal.start/end (null: keep)
    ema_steps: 50
    window: 100
    check_every: 25
    tol: 0.05
    patience: 2
  samples_per_stream: 500     # random samples of every stream per step (paper §II.J: 500), per 10 s of video
  samples_max: 1000           # ... at most (peak memory ~linear in it: docs/decisions.md R6); beyond, fit.steps scales
  heading_knot_s: 5.0         # about this many s between IMU heading knots: 3 (the paper's) up to 12.5 s, 61 at 300 s
  resume: false               # continue from <run dir>/checkpoint.pt
  skip_if_done: true          # a run dir whose summary.json says "ok" is skipped (idempotent sweeps)
  checkpoint_every: 250       # steps between checkpoints (Ctrl-C also writes one)
  checkpoint_every_s: 60      # and every 60 s of wall time, so a job killed outright (SIGKILL) loses <= 60 s
  threads: 2                  # torch CPU threads
  progress: true              # tqdm progress bar with the current loss terms
  residual_chunk: 2048        # samples per chunk when computing the Table I residuals
  warmup_steps: 150           # warm start of camera + root onto phone attitude / detections (decisions.md)
  warmup_lr: 1.0e-2
  home_model: heading         # heading: R_nn' = Rz(psi(t)); full: SLERP of three learned full rotations (home_model.py)
  save_video_phase: false     # fit.mode=video: also write video_phase.pt, the fit at the step the sensors would join
  start_from: null            # fit.mode=fusion: a video fit's video_phase.pt (same trial and config but fit.mode):
                              # its first calib_start steps are this fit's, bit for bit, so they are skipped
  session: joint              # with trial.dirs: joint = a session's trials share body scale, marker offsets and R_sb
                              # per sensor set (pblfusion/session.py); separate = every trial alone, one
                              # after another; batch = every trial alone, all in one loop (pblfusion/batch.py)

hydra:
  job:
    chdir: false
  run:
    dir: outputs/fit/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/fit/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.override_dirname}
