"""What the library accepts from a user, in one light module (no JAX, no MuJoCo): the ranges the
validators enforce and the defaults of the command line's studies. The modules that check or use
these values import them from here, and `hipexo --help` states them without importing the heavy
libraries."""

# A subject's fields (adults; see README). Checked before anything is built or compiled.
SUBJECT_RANGES = {
    "body_mass_kg": (30.0, 200.0),
    "height_m": (1.2, 2.2),
    "speed_mps": (0.4, 2.0),
    "stride_cv": (0.0, 0.1),
    "amp_cv": (0.0, 0.1),
    "load_scale": (0.0, 3.0),
    "event_speed_factor": (0.5, 1.5),
    "event_load_kg": (0.0, 60.0),
}
# The assist profile's timings, % of the gait cycle (the paper's bounds); t_offset > t_peak.
PEAK_BOUNDS_PCT = (15.0, 40.0)
OFFSET_BOUNDS_PCT = (30.0, 55.0)
SEED_MAX = 2 ** 32 - 1  # the PRNG's seeds: 32-bit unsigned
MODES = ("free", "zero-torque", "assist")  # fixed-mode simulation (`sim.MODES`)
# The assisted sides in a fixed-mode simulation: the paper's device assists one hip (the left);
# the hip-exo studies whose metabolic savings docs/walker.md compares against assist both.
SIDES = {"left": (True, False), "both": (True, True)}
HUMANS = ("tracked", "walker")  # the simulated wearer: torque-tracked legs on a fixed pelvis, or the reflex walker
WALK_SECONDS = (1.0, 900.0)  # a walker's fixed-mode simulation, s (`hipexo simulate --human walker --seconds`)
IMPLS = ("jax", "warp")  # MJX implementations of the physics step
PRESETS = ("paper-nominal", "adults")  # populations
PERSONALIZERS = ("lspi", "bayesopt", "cmaes", "fixed", "oracle", "metabolic_bo", "metabolic_cmaes", "metabolic_refine")
# `hipexo compare`'s methods, the η ones (`personalizers.METHODS`' names)
COMPARE_DEFAULT = ("lspi", "bayesopt", "cmaes", "fixed", "oracle")
# A population study's defaults (`study.StudySpec`). The chunk, from the measured cost curve
# (`experiment.stream.STEP_US`, docs/throughput.md): on the 2-core CPU a lane-step is cheapest in
# the widest loop (25,000 lane-steps/s at 1 lane, 59,200 at 16, 119,600 at 64), and compaction
# removes the tail that once made wide chunks wait for their last subject, so a chunk is as wide
# as the population up to 48: the main job (48 adults, BO) in one compacting chunk took 243 s
# against 672 s as two chunks of 24 without compaction (`hipexo bench --population 48`). The price:
# a chunk is the unit a Ctrl-C keeps, so an interrupted main job restarts from nothing.
STUDY = {"preset": "adults", "subjects": 48, "seed": 0, "chunk_size": 48}
# `hipexo run`'s personalizer where its config names none: the winner on the held-out population
# (256 adults of seed 0, tuned on 256 of seed 1; docs/heldout.md). ProtocolConfig's own default,
# which every study and the paper's experiment vary from, stays the paper's LSPI.
RUN_PERSONALIZER = "bayesopt"
# The encoder-velocity filter's cut-off (`--velocity-cutoff-hz`), Hz: the filtered velocity also
# damps the admittance loop's motor, and below ~10 Hz its lag breaks the loop, and the detected
# cycles with it (measured: 5 Hz fails for the nominal subject).
VELOCITY_CUTOFF_HZ = (10.0, 500.0)
