"""Settings of body registration (``gdna fit --body-only``), each constant with its origin."""

from __future__ import annotations

import dataclasses

# Scan units the extent test tries, as metres per unit. "free" (no unit fits) is handled apart.
UNITS: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}
AXES = ("x", "y", "z", "-x", "-y", "-z")


@dataclasses.dataclass(frozen=True)
class StageConfig:
    """One coarse-to-fine stage of the optimisation (all hypotheses that survive run batched)."""

    name: str
    steps: int
    body_points: int  # body vertices used (0: all); a fixed random subset per stage
    scan_points: int  # scan samples used for the scan-to-body term
    sigma: float  # Geman-McClure scale (metres) of the distance terms; shrinks stage by stage
    lr_rot: float  # Adam step of the global rotation (radians)
    lr_transl: float  # Adam step of the translation (metres)
    lr_pose: float  # Adam step of the local rotations (radians); 0 freezes the pose
    lr_betas: float  # Adam step of the betas (phenotype units); 0 freezes them
    keep: int  # hypotheses kept (lowest loss) after the stage
    # ours: besides the ``keep`` best, the best this many of every up hypothesis go on. The wide-sigma stages
    # can prefer a body upside down in a long dress or box skirt (held-out seed 4321: 3 of 20 scans), which
    # only the tight refine stage tells apart (s0005_p00: refine loss 0.35 upright against 0.70 inverted;
    # docs/registration.md, "Up"). Keeping only per up (2 each) cost benchmark scans the right yaw.
    keep_each_up: int = 0
    weight_tips: float = 0.0  # weight of the tips term (RegistrationConfig.tip_*); 0 leaves it out
    # Body-to-scan distances read from the scan's distance grid (trilinear between nodes
    # RegistrationConfig.grid_spacing apart, so up to ~1 cm off near the surface) instead of exact
    # nearest-sample queries: for stages whose sigma is much wider than the spacing.
    grid_distance: bool = False
    # ours: re-take the betas linearisation every this many steps (0: only at the stage's start) and once
    # more before the final losses that rank the hypotheses. Anny's rest shape is piecewise in the betas:
    # a 0.05 step off the linearisation point is 12 mm off the exact body, and the refine stage from a GT
    # start drifted to 40.6 mm v2v without it, 11.6 mm with it (every 20 steps; 777 s0002_p00).
    relinearise_every: int = 0


# ours: few points and a wide sigma while the hypotheses are many, all vertices and a tight sigma
# last; benchmark set seed 7, variants tried in docs/registration.md, "Stages".
DEFAULT_STAGES = (
    StageConfig("orient", steps=60, body_points=600, scan_points=1000, sigma=0.10,
                lr_rot=0.05, lr_transl=0.02, lr_pose=0.03, lr_betas=0.02, keep=4, keep_each_up=2,
                weight_tips=3.0, grid_distance=True),
    StageConfig("pose", steps=120, body_points=2500, scan_points=3000, sigma=0.05,
                lr_rot=0.02, lr_transl=0.01, lr_pose=0.03, lr_betas=0.02, keep=1, keep_each_up=1,
                weight_tips=3.0, relinearise_every=20),
    StageConfig("refine", steps=80, body_points=0, scan_points=8000, sigma=0.02,
                lr_rot=0.005, lr_transl=0.003, lr_pose=0.01, lr_betas=0.01, keep=1, relinearise_every=20),
)


# ours: the "refine" stage's sigma and rates on a subset of points, for the limb search's hypotheses. The
# "pose" stage's settings could not tell limbs apart: with them the GT arms ended at a higher loss than the wrong
# arm and swung 35 and 92 degrees away (777 s0002_p00); with the refine's, GT arms and the right re-placed arm
# have the lowest losses.
# The betas stay as the refine left them (each hypothesis would need its own linearisation: 2.3 of 5.2 s).
# Rates: the refine's, the pose's twice (30 steps at 0.01 left a re-placed forearm 12 degrees off, at 0.02 3;
# 777 s0002_p00, docs/registration.md "Betas relinearised, limb search").
LIMB_STAGE = StageConfig("limbs", steps=30, body_points=1500, scan_points=3000, sigma=0.02,
                         lr_rot=0.005, lr_transl=0.003, lr_pose=0.02, lr_betas=0.0, keep=1)


# A hand raised to the face (bone, rotation-vector axis, radians): the arms of the start bends "left-hand-up",
# "right-hand-up" and "both-hands-up" (RegistrationConfig.start_bends).
LEFT_HAND_AT_FACE = (("LeftArm", 0, -0.9), ("LeftArm", 1, -0.8), ("LeftArm", 2, -0.8), ("LeftForeArm", 0, -1.1),
                     ("LeftForeArm", 1, -0.8), ("LeftForeArm", 2, -0.6))
RIGHT_HAND_AT_FACE = (("RightArm", 0, -0.9), ("RightArm", 1, 0.8), ("RightArm", 2, 0.8), ("RightForeArm", 0, -1.1),
                      ("RightForeArm", 1, 0.8), ("RightForeArm", 2, 0.6))


@dataclasses.dataclass(frozen=True)
class RegistrationConfig:
    """Everything body registration needs; defaults are the measured settings (docs/registration.md)."""

    # -- reading the scan ---------------------------------------------------------------
    # ours: ~1 cm between area-weighted samples on a 1.8 m^2 body, finer than the last sigma.
    sample_points: int = 20000
    min_points: int = 100  # the bad-input list: fewer points is not a scan
    max_faces: int = 2_000_000  # the issue: "> 2M faces" are subsampled with a notice
    # ours: 2nd (3rd) principal extent below this fraction of the 1st is a line (a plane).
    degenerate_ratio: float = 1e-3
    # ours: vertices farther from the median point than this x the median distance are dropped with a notice
    # (a person's median radius is ~0.5 m: 50 m out is no part of a scan; issue 20's vertex at 1e30).
    far_outlier_factor: float = 100.0
    # ours: drop a sample whose k-th neighbour distance exceeds factor x the median (scale-free).
    outlier_neighbours: int = 8
    outlier_factor: float = 4.0
    extent_quantile: float = 0.002  # ours: robust extent along the principal axis

    # -- units and orientation ----------------------------------------------------------
    # the issue: people 0.5-2.5 m; the fitting unit nearest (log scale) to 1.7 m wins.
    min_height_m: float = 0.5
    max_height_m: float = 2.5
    typical_height_m: float = 1.7
    # ours: +-pc2 are up hypotheses too when its robust extent is >= this x pc1's (a T-pose's arm span
    # is ~1.0-1.08 x its height, an A-pose's width ~0.6 x; tests/upright_cases.py).
    second_up_ratio: float = 0.8
    # ours: benchmark set, 4 -> 8 yaws took s0008_p01 264 -> 27 mm (docs/registration.md).
    yaws_deg: tuple[float, ...] = (0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0)
    # ours: library names or start_bends names; benchmark set 50.5 -> 45.3 mm with the bends (docs/registration.md).
    start_poses: tuple[str, ...] = ("a-pose", "t-pose", "arms-down", "arms-forward", "crouch", "stride-left",
                                    "stride-right", "left-hand-up", "right-hand-up", "forearms-forward", "both-hands-up")
    # ours: name -> (bone, rotation-vector axis, radians) per bent bone, world-aligned axes (-X swings
    # a thigh forward, +X bends a knee, -Z / +Z swing the left / right upper arm forward); round or
    # inverse-kinematics angles, not tuned (set B, set C: docs/registration.md, "Yaws and start poses").
    start_bends: tuple[tuple[str, tuple[tuple[str, int, float], ...]], ...] = (
        ("arms-down", (("LeftArm", 1, 0.6), ("RightArm", 1, -0.6))),
        ("arms-forward", (("LeftArm", 2, -1.4), ("RightArm", 2, 1.4))),
        ("crouch", (("LeftUpLeg", 0, -1.0), ("RightUpLeg", 0, -1.0), ("LeftLeg", 0, 1.4), ("RightLeg", 0, 1.4))),
        ("stride-left", (("LeftUpLeg", 0, -0.5), ("RightUpLeg", 0, 0.3), ("RightLeg", 0, 0.4))),
        ("stride-right", (("RightUpLeg", 0, -0.5), ("LeftUpLeg", 0, 0.3), ("LeftLeg", 0, 0.4))),
        ("left-hand-up", LEFT_HAND_AT_FACE + (("RightArm", 1, -0.6),)),  # the other arm as in arms-down
        ("right-hand-up", RIGHT_HAND_AT_FACE + (("LeftArm", 1, 0.6),)),
        ("forearms-forward", (("LeftArm", 0, 0.1), ("LeftArm", 1, 0.6), ("LeftArm", 2, -0.2),
                              ("LeftForeArm", 0, -0.6), ("LeftForeArm", 1, 0.2), ("LeftForeArm", 2, -0.3),
                              ("RightArm", 0, 0.1), ("RightArm", 1, -0.6), ("RightArm", 2, 0.2),
                              ("RightForeArm", 0, -0.6), ("RightForeArm", 1, -0.2), ("RightForeArm", 2, 0.3))),
        # ours (2026-12-25): both hands at the face, the arms of left-hand-up and right-hand-up together. Fresh seed
        # 6174 s0009_p01, a jump with both arms raised, was registered facing backwards with its arms twisted (30.9 mm
        # scan-to-body, refine loss 0.421; the scan's true body 0.297); from this start 20.3 mm, 0.355.
        ("both-hands-up", LEFT_HAND_AT_FACE + RIGHT_HAND_AT_FACE),
    )
    # ours: pose-library starts changed no benchmark scan at 1.5x the time; off (they flatter the benchmark).
    library_starts: int = 0

    # -- tips: the scan's geodesic extremities (gdna_cli.fit.extremities) against the body's ----
    # ours: benchmark set 45.3 -> 26.0 mm, set B 51.6 -> 38.1 (docs/registration.md, "Tips").
    tip_count: int = 5
    # ours: farthest point within this geodesic radius (m): a hand's fingertips or a foot count once.
    tip_radius: float = 0.3
    # ours: the samples' surface graph: nearest neighbours, edges up to this long (m; samples ~1 cm apart).
    tip_neighbours: int = 8
    tip_max_edge: float = 0.05
    # ours: separate parts (>= tip_min_part of the samples) joined across gaps up to this (m) before the
    # tips are found (tests/upright_cases.py: decimated parts lie 3-6 cm apart).
    tip_bridge_gap: float = 0.15
    # ours: a hand of a 1k-face character is ~2% of the samples; stray debris clusters stay apart
    tip_min_part: float = 0.005
    # ours: Geman-McClure scale (m) of matched tips; benchmark set 27.7 -> 26.0 mm at 0.3 (from 0.2).
    tip_sigma: float = 0.3
    # ours: matched tips this close (m) cost nothing; objective floor 18.7 -> 16.2 mm (docs/registration.md).
    tip_tolerance: float = 0.1

    # -- inside/outside -----------------------------------------------------------------
    # ours: winding-number grid spacing and padding (m); 2.5 cm keeps the grid ~150k points.
    grid_spacing: float = 0.025
    grid_padding: float = 0.10

    # -- loss weights (dimensionless: distance terms are Geman-McClure values in [0, 1)) ----
    # the issue: loose clothes must not inflate the body; outside also uses a wider sigma.
    weight_outside: float = 1.0
    # ours: benchmark set 26.0 -> 25.7 mm from 0.5, objective floor 22.1 -> 18.7 (docs/registration.md).
    weight_inside: float = 0.1
    # ours: benchmark set, 1.0 gave 50.7 mm against 45.3 (docs/registration.md, "Other weights").
    outside_sigma_factor: float = 2.0
    weight_scan_to_body: float = 1.0  # ours: 0.5 / 0.25 moved the objective floor within noise
    # ours: 2x the stage sigma: a limb hidden in the torso still feels the scan's (1x left arms inside).
    scan_sigma_factor: float = 2.0
    # ours: hinge ranges (knees, elbows) from the pose library (``limit_poses``), widened by
    # ``limit_margin_rad``; the rig's elbows are no textbook hinges (docs/registration.md).
    weight_hinge: float = 1.0
    # ours: squared local rotation (rad^2) over bones, mostly against twist; 0.0002 did not help.
    weight_pose: float = 0.002
    # ours: squared excess (rad^2) over each bone's largest angle and per-axis range over ``limit_poses``
    # plus ``limit_margin_rad``; textbook limits scored a GT pose 6.7 against 0.31 for a wrong fit.
    weight_limits: float = 1.0
    limit_poses: tuple[str, ...] = ("cmu-01-01", "cmu-01-03", "walk", "run", "jump", "sit", "crouch",
                                    "arms-up", "t-pose", "a-pose")
    # ours: ~3 sigma of a 0.08 rad per-axis jitter, a person slightly beyond any mocap frame.
    limit_margin_rad: float = 0.25
    # ours: squared depth (m^2) of elbows and wrists in a capsule around the spine; GT poses keep >= 0.124 m.
    weight_clearance: float = 100.0
    clearance_radius: float = 0.10
    # ours: squared distance from the neutral 0.5 per value; 0.1 cost benchmark set 18.5 -> 20.0 mm.
    weight_betas: float = 0.01

    # -- optimisation -------------------------------------------------------------------
    stages: tuple[StageConfig, ...] = DEFAULT_STAGES
    # ours: after the stage of this name ("refine"), the best start is tried with each arm and each leg in
    # the configuration of every other start pose (fit.register.search_limbs), as many hypotheses run by
    # ``limb_stage``; the lowest loss goes on. "" (the default) leaves the search out: it made held-out seed
    # 4321 worse (benchmarks/register.py: 41.6 -> 46.1 mm mean v2v) and seed 7 no better (34.6 -> 35.3 mm),
    # though dev seed 777's registered arms were a local minimum (docs/registration.md).
    limb_search_after: str = ""
    limb_stage: StageConfig = LIMB_STAGE
    # ours: finite-difference step of the betas Jacobian (shape linearised at each stage start).
    betas_fd_step: float = 0.05
    seed: int = 0

    @property
    def stage_count(self) -> int:
        """How many stages a registration reports progress for (the limb search counts as one)."""
        return len(self.stages) + any(s.name == self.limb_search_after for s in self.stages)
