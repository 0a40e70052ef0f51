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
    weight_tips: float = 0.0  # weight of the tips term (FitConfig.tip_*); 0 leaves it out
    # Body-to-scan distances read from the scan's distance grid (trilinear between nodes
    # FitConfig.grid_spacing apart, so up to ~1 cm off near the surface) instead of exact
    # nearest-sample queries: for stages whose sigma is much wider than the spacing.
    grid_distance: bool = False


# Chosen by measuring on synthetic scans (benchmarks/register.py): few points and large sigma
# while the hypotheses are many and far off, all vertices and a tight sigma for the last stage.
# Tried and not kept (benchmark on /tmp/reg20 = synth seed 7, mean v2v 45.3 mm at these values):
# - keep=8 after "orient": 49.5 mm (s0008_p00 61 -> 146 mm: a lower-loss, worse start won), +1.3 s;
# - keep=3 after "pose" (the refine loss picks among 3): 45.3 mm, 2 scans moved +-15 mm, +3 s;
# - pruning "orient" to its 40 best of 112 hypotheses after 30 of 60 steps (successive halving,
#   the survivors' runs unchanged): orient 14.5 -> 10.5 s, but 66.5 mm: the start that wins
#   s0007_p01 was pruned (20 -> 445 mm). The ranking is not settled at step 30: on 10 scans the
#   final top 4 sat as low as rank 39 of 112 there (23 at step 30, 51 at step 20).
# The nearest-neighbour lookups (scipy cKDTree) took ~13.5 of a 23 s scan on one core, 5.5 s of it
# the body-to-scan queries of "orient" (112 hypotheses x 600 points per step): "orient" reads
# those distances from the scan's distance grid instead (/tmp/reg20 with weight_inside 0.1: 25.7
# -> 21.2 mm, 25.2 -> 18.7 s per scan, two benchmarks side by side). The scan-to-body queries
# against each hypothesis' body are near their floor: for 112 hypotheses x 600 body points against
# 1000 scan points, the 112 per-step trees take ~0.08 s, torch.cdist over all hypotheses 0.4-2.4 s,
# a matmul argmin 0.5-0.8 s. Fewer scan points in "orient" (600 instead of 1000) saved ~2 s per
# scan but cost accuracy on all three sets: /tmp/reg20 18.5 -> 18.6 mm, /tmp/reg20c 22.4 -> 23.0,
# /tmp/reg20b 31.2 -> 33.4.
DEFAULT_STAGES = (
    StageConfig("orient", steps=60, body_points=600, scan_points=1000, sigma=0.10,
                lr_rot=0.05, lr_transl=0.02, lr_pose=0.03, lr_betas=0.02, keep=4, weight_tips=3.0,
                grid_distance=True),
    StageConfig("pose", steps=120, body_points=2500, scan_points=3000, sigma=0.05,
                lr_rot=0.02, lr_transl=0.01, lr_pose=0.03, lr_betas=0.02, keep=1, weight_tips=3.0),
    StageConfig("refine", steps=80, body_points=0, scan_points=8000, sigma=0.02,
                lr_rot=0.005, lr_transl=0.003, lr_pose=0.01, lr_betas=0.01, keep=1),
)


@dataclasses.dataclass(frozen=True)
class FitConfig:
    """Everything body registration needs; defaults are the measured settings."""

    # -- reading the scan ---------------------------------------------------------------
    # Surface samples drawn area-weighted from the mesh (a point cloud is subsampled to this).
    # 20k samples leave ~1 cm between neighbours on a 1.8 m^2 body: finer than the last sigma.
    sample_points: int = 20000
    # Fewer points than this is not a scan (the bad-input list).
    min_points: int = 100
    # Faces above this are subsampled with a notice (the issue: "> 2M faces").
    max_faces: int = 2_000_000
    # A scan whose second (third) principal extent is below this fraction of the first is a
    # line (a plane): degenerate input. A person's thinnest extent is ~15% of their height.
    degenerate_ratio: float = 1e-3
    # Statistical outlier removal: a sample whose distance to its k-th neighbour exceeds
    # factor x the median of that distance is dropped (scale-free, so before the units are known).
    outlier_neighbours: int = 8
    outlier_factor: float = 4.0
    # Robust extent: quantiles of the samples along the principal axis (drops stray points).
    extent_quantile: float = 0.002

    # -- units and orientation ----------------------------------------------------------
    # The issue: people between 0.5 and 2.5 m; among fitting units the one nearest (in log
    # scale) to a typical adult's 1.7 m wins (decides cm vs inches).
    min_height_m: float = 0.5
    max_height_m: float = 2.5
    typical_height_m: float = 1.7
    # Yaw hypotheses about the up axis (degrees): the principal axes fix up to a sign and the
    # facing to one of four directions (the depth axis is not always the thinnest when posed),
    # but a posed body's principal axes can be ~45 deg off its facing: with four yaws benchmark
    # scan s0008_p01 ended at v2v 264 mm, with these eight (45 deg apart) at 27 mm.
    second_up_ratio: float = 0.8  # +-pc2 are up hypotheses too when its robust extent is >= this x pc1's: a T-pose's arm span is ~1.0-1.08 x its height (tests/upright_cases.py), an A-pose's width ~0.6 x
    yaws_deg: tuple[float, ...] = (0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0)
    # Start poses: library names (a-pose is the rig's rest pose) or start_bends names. The four bends took the benchmark's mean from 50.5 to 45.3 mm (s0001_p00 78 -> 17,
    # s0002_p01 121 -> 54 mm; s0006_p00 121 -> 159, s0008_p00 41 -> 61 mm) at 1.5x the time.
    start_poses: tuple[str, ...] = ("a-pose", "t-pose", "arms-down", "arms-forward", "crouch", "stride-left",
                                    "stride-right", "left-hand-up", "right-hand-up", "forearms-forward")
    # Generic start poses made by bending the rest pose: name -> (bone, rotation-vector axis,
    # radians) per bent bone (world-aligned axes: -X swings a thigh forward, +X bends a knee,
    # -Z / +Z swing the left / right upper arm forward). Not taken from the pose library: a
    # reach (hands in front), a crouch and a stride each way, the failure modes seen on the
    # benchmark (arms left in the torso, legs straight under a crouch or a step). The angles are
    # round values picked by rendering the poses (a clear reach, crouch or step, within the joint
    # limits: tests/test_fit.py), not tuned on the benchmark.
    # "arms-down" lowers both upper arms by 0.6 rad about the forward axis (+Y lowers the left
    # arm): the relaxed standing pose (without it hanging arms were lost inside the torso).
    # Tried: "arms-back" (upper arms 0.6 rad back and 0.6 down, elbows 0.3: hands behind the hips)
    # for s0009_p00 (hands behind the back, fitted crossed): that scan unchanged (171 mm), /tmp/reg20
    # 41.2 against 41.9 mm (one other scan moved 31 -> 18 mm), +14% time.
    # Tried: a CMU-mocap stand (clavicles raised 0.5 rad, -Y for the left one, upper arms lowered
    # 1.1 rad and swung forward 0.5 rad: the library's cmu-01-01 medians) as an 8th start: it won
    # no scan of /tmp/reg20 (45.4 mm); alone, from it s0009_p00 ended at 75 mm (arms 170-220 mm
    # off), not near its GT (a CMU frame with those clavicles).
    # "left-hand-up" / "right-hand-up": one hand at the face (a call, a hand on the cheek), the other
    # arm down; an asymmetric pose the symmetric starts do not reach. The angles are an inverse-
    # kinematics fit of the wrist to 10 cm before the head and 9 cm to its side (pose prior 0.009),
    # rounded to 0.1 rad. /tmp/reg20b s0008_p01 (a hand at the face, fitted with the hands swapped)
    # 185 -> 69 mm, the set 37.6 -> 31.8; /tmp/reg20 unchanged (19.1); +3.5 s per scan (two
    # benchmarks side by side: 18.9 -> 22.6 s).
    # "forearms-forward": upper arms down, elbows bent ~90 deg, forearms forward (holding something);
    # an inverse-kinematics fit of elbows 27 cm below the shoulders and wrists 24 cm before them,
    # rounded to 0.1 rad. Added after looking at a failure of /tmp/reg20c (synth seed 13, till then
    # held out): 24.7 -> 22.4 mm (s0001_p01 46 -> 23, s0006_p01 89 -> 67, arms still crossed);
    # /tmp/reg20b 31.8 -> 31.2 (s0009_p00 46 -> 32); /tmp/reg20 19.1 -> 18.5 (24.0 s per scan alone).
    start_bends: tuple[tuple[str, tuple[tuple[str, int, float], ...]], ...] = (
        ("arms-down", (("LeftArm", 1, 0.6), ("RightArm", 1, -0.6))),
        ("arms-forward", (("LeftArm", 2, -1.4), ("RightArm", 2, 1.4))),
        ("crouch", (("LeftUpLeg", 0, -1.0), ("RightUpLeg", 0, -1.0), ("LeftLeg", 0, 1.4), ("RightLeg", 0, 1.4))),
        ("stride-left", (("LeftUpLeg", 0, -0.5), ("RightUpLeg", 0, 0.3), ("RightLeg", 0, 0.4))),
        ("stride-right", (("RightUpLeg", 0, -0.5), ("LeftUpLeg", 0, 0.3), ("LeftLeg", 0, 0.4))),
        ("left-hand-up", (("LeftArm", 0, -0.9), ("LeftArm", 1, -0.8), ("LeftArm", 2, -0.8), ("LeftForeArm", 0, -1.1),
                          ("LeftForeArm", 1, -0.8), ("LeftForeArm", 2, -0.6), ("RightArm", 1, -0.6))),
        ("right-hand-up", (("RightArm", 0, -0.9), ("RightArm", 1, 0.8), ("RightArm", 2, 0.8), ("RightForeArm", 0, -1.1),
                           ("RightForeArm", 1, 0.8), ("RightForeArm", 2, 0.6), ("LeftArm", 1, 0.6))),
        ("forearms-forward", (("LeftArm", 0, 0.1), ("LeftArm", 1, 0.6), ("LeftArm", 2, -0.2),
                              ("LeftForeArm", 0, -0.6), ("LeftForeArm", 1, 0.2), ("LeftForeArm", 2, -0.3),
                              ("RightArm", 0, 0.1), ("RightArm", 1, -0.6), ("RightArm", 2, 0.2),
                              ("RightForeArm", 0, -0.6), ("RightForeArm", 1, -0.2), ("RightForeArm", 2, 0.3))),
    )
    # Further start poses picked from the pose library (``limit_poses``) by farthest-point
    # sampling of the limbs' local rotations away from the starts above: a reach forward or a
    # stride is not reached from an A-pose: on benchmark scan s0002_p01 (a forward reach) the
    # arms ended crossed and the body turned ~30 deg off from the A-pose (v2v 191 mm); a library
    # start won with 47 mm. Costs: 2x the hypotheses in the first stage. Off by default: the
    # library also made the synthetic poses, so these starts flatter the benchmark. With four
    # yaws and no bent starts they won s0002_p01 / s0001_p00 (48 / 17 mm against 121 / 79 mm);
    # with the eight yaws and the bent starts above, 4 of them changed no scan's result (mean
    # 45.3 mm either way) at 1.5x the time (benchmarks/register.py --library-starts 4).
    library_starts: int = 0
    # Tried: a greedy limb search after "orient" (each kept hypothesis tried a grid of 48 arm and
    # 36 leg poses per limb, upper bone swung, elbow or knee bent, the rest held, and kept the
    # lowest loss; 2 rounds, +0.4 s). With its own random stream: /tmp/reg20 45.1 mm (median 25.1),
    # one scan changed (27.0 -> 24.5 mm). When it shared the stages' stream the mean read 43.1:
    # other point subsets alone moved single scans by 10-40 mm (s0000_p00 10 -> 27, s0005_p00
    # 109 -> 71), so differences of ~2 mm in the mean are noise.

    # -- tips: the scan's geodesic extremities (gdna_cli.fit.extremities) against the body's ----
    # The body's tips are the extremities of the neutral rest body (the feet, the hands and the
    # head); the scan's are found the same way on its samples. A long-range cue for the first
    # stages: the nearest-point terms cannot pull an arm out of the torso. Left out of the last
    # stage: a shoe's toe is 6-8 cm ahead of the body's (measured on the synthetic scans).
    # Measured (benchmarks/register.py, mean v2v, /tmp/reg20 = synth seed 7 and /tmp/reg20b = seed
    # 11): without tips 45.3 / 51.6 mm; body tip to nearest scan tip plus scan tip to nearest body
    # tip 95.7 mm on reg20 (a scan whose hands were not found was fitted upside down, 1049 mm);
    # scan tip to nearest body tip only 41.6; matched one to one 39.5 / 50.6; with the torso
    # clearance below 39.7 / 49.5 (medians 25.4 / 30.9) at weight 1 and sigma 0.1 m. Then, with the
    # clearance: weight 3 29.5 / 53.3; sigma 0.2 m 33.0 / 45.3; both 27.7 / 41.2 (medians 23.4 /
    # 22.3); weight 5 and sigma 0.2 32.2 on reg20; weight 3 and sigma 0.3 (these values) 26.0 /
    # 38.1 (medians 22.5 / 23.0).
    tip_count: int = 5
    # An extremity is the farthest point within this geodesic radius (metres): the fingertips of
    # a hand (~20 cm apart through the palm) and the toe and heel of a foot count once.
    tip_radius: float = 0.3
    # The surface graph of the samples: nearest neighbours, edges up to this long (metres;
    # samples are ~1 cm apart).
    tip_neighbours: int = 8
    tip_max_edge: float = 0.05
    tip_bridge_gap: float = 0.15  # separate parts (>= tip_min_part of the samples) joined across gaps up to this (m): tests/upright_cases.py's decimated parts lie 3-6 cm apart
    tip_min_part: float = 0.005  # a hand of a 1k-face character is ~2% of the samples; stray debris clusters stay apart
    # Geman-McClure scale of the distances (metres) between the scan's tips and the body tips
    # matched to them one to one. A scan's hand touching the hip or thigh is not an extremity (on
    # the 40 scans of two benchmark sets 18 of 200 tips were missed, 4 spurious), so body tips
    # left without a scan tip cost nothing.
    tip_sigma: float = 0.3
    # Distances between matched tips up to this (metres) cost nothing: a shoe's toe is 6-8 cm ahead
    # of the foot's, hair rises above the head; within it the surface terms place the tips.
    # Objective floor (start at the GT params, run "pose" and "refine", mean v2v to the GT body on
    # 8 scans of /tmp/reg20, weight_inside 0.1): tolerance 0 18.7 mm, 0.05 17.6, 0.1 16.2; the
    # tips left out of "pose" 16.7. Benchmark with both changes: /tmp/reg20 21.2 -> 19.1 mm,
    # /tmp/reg20b 38.6 -> 37.6 (medians 19.2 -> 18.7, 17.5 -> 18.7).
    tip_tolerance: float = 0.1

    # -- inside/outside -----------------------------------------------------------------
    # Winding-number grid spacing and padding (metres): 2.5 cm keeps the grid ~150k points.
    grid_spacing: float = 0.025
    grid_padding: float = 0.10

    # -- loss weights (dimensionless: distance terms are Geman-McClure values in [0, 1)) ----
    # Body points outside the scan cost this much more than inside: loose clothes must not
    # inflate the body (the issue). Outside also uses a 2x wider sigma so it keeps pulling.
    weight_outside: float = 1.0
    # Inside is not free: before the tips and the torso clearance, with 0.15 an arm hanging at the
    # side drifted into the torso in the later stages (benchmark s0002_p00: 22 mm after the first
    # stage, 39 mm at the end; mean of 20 scans 63 mm); 0.5 kept it out (21 mm; mean 57 mm).
    # With them, the pull of loose clothes on the body inside dominates: from the GT params,
    # "pose" and "refine" ended 22.1 mm off the GT body at 0.5 (legs 35 mm: shins and feet pulled
    # down, the body fattened), 24.1 at 1.0, 19.8 at 0.25, 18.7 at 0.1, 18.5 at 0.05 (8 scans of
    # /tmp/reg20). Benchmark /tmp/reg20: 26.0 -> 25.7 mm (median 22.5 -> 20.2); with the distance
    # grid in "orient" 21.2 (median 19.2); /tmp/reg20b 38.1 -> 38.6 (median 23.0 -> 17.5).
    weight_inside: float = 0.1
    # Also measured on the objective floor above (inside 0.1, tip tolerance 0.1: 16.2 mm), not
    # kept: the scan-to-body weight 0.5 / 0.25 15.7 / 16.3 (noise), its sigma factor 1 / 0.5 20.1 / 19.1,
    # weight_outside 2 18.0, outside_sigma_factor 3 17.1, 160 "refine" steps 19.3 (drifts further),
    # "refine" sigma 0.03 15.9; scan samples nearest the feet (shoes) weighted 0.3 or 0 in the
    # scan-to-body term: "refine" alone from the GT put the legs 28-31 mm off instead of 19.
    # outside_sigma_factor 1.0 tried: /tmp/reg20 50.7 mm (median 25.5) against 45.3 (26.3): s0008_p00 61 -> 19 mm
    # but s0006_p00 159 -> 310 mm (turned the wrong way).
    outside_sigma_factor: float = 2.0
    weight_scan_to_body: float = 1.0
    # The scan-to-body term sees 2x the stage sigma: a limb hidden inside the torso still
    # feels the scan's limb pulling (measured on synthetic scans; 1x left arms inside).
    scan_sigma_factor: float = 2.0
    # Hinges (knees, elbows) bend one way: squared flexion below the hinge's lowest flexion and
    # squared sideways bend beyond its largest, both taken from the pose library (see
    # ``limit_poses``) and widened by ``limit_margin_rad`` (rad^2). Measured on the library: the
    # knees are clean hinges (flexion >= -0.17, sideways <= 0.02 rad), the rig's elbows are not
    # (flexion down to -0.75, sideways up to 0.74 rad), so fixed textbook hinges fought true poses.
    weight_hinge: float = 1.0
    # Pose prior: squared local rotation (rad^2) summed over bones; weak, mostly against twist.
    # Not weak against mocap poses: on benchmark scan s0009_p00 (a CMU frame, 87 mm) the GT pose
    # pays 0.049 of it against the fit's 0.013 while the data terms tie (body-to-scan 0.0757 vs
    # 0.0749, scan-to-body 0.1459 vs 0.1461), so the GT loses (0.276 vs 0.234). 0.0002 did not
    # help: /tmp/reg20 45.2 mm (median 33.6) against 45.3 (26.3), synth seed 11 52.3 (40.0)
    # against 51.6 (37.0); the bad fits got better, the good ones looser. Ranking the hypotheses
    # after each stage without it (optimising with it) changed no bad fit: /tmp/reg20 45.2 mm
    # (median 27.2); their GT poses were not among the survivors.
    weight_pose: float = 0.002
    # Tried: leaving the six finger bones out of this prior (mocap thumbs sit at ~2 rad: on
    # s0009_p00 the thumbs and finger bases were 13.7 of the GT pose's 24.4 rad^2, and without
    # them the GT pose's loss is below the fit's): /tmp/reg20 41.9 mm against 39.7, /tmp/reg20b
    # 51.3 against 49.5 (with the tips and the torso clearance); s0009_p00 stayed at 171 mm.
    # Soft joint limits: squared excess (rad^2) of |rotation| over the bone's limit, the largest
    # angle of that bone over ``limit_poses`` plus ``limit_margin_rad``, and of each rotation-vector
    # component beyond its range over ``limit_poses`` widened by the same margin (without the
    # per-axis range nothing stops the spine bones twisting together). Limits from the rig's
    # own mocap replace textbook ranges, which put e.g. the thumbs' 2.3-3.1 rad and the hip
    # joints' 0.9 rad of this rig out of range: the GT pose of benchmark scan s0008_p01 scored
    # 6.7 against 0.31 for a wrong fit; with these limits it scores 0.23 (0.18 refined).
    weight_limits: float = 1.0
    limit_poses: tuple[str, ...] = ("cmu-01-01", "cmu-01-03", "walk", "run", "jump", "sit", "crouch",
                                    "arms-up", "t-pose", "a-pose")
    # 0.25 rad: about 3 sigma of a 0.08 rad per-axis jitter (a pose near the library's edge,
    # slightly varied), and a person slightly beyond any mocap frame.
    limit_margin_rad: float = 0.25
    # Torso clearance: squared depth (m^2) of the elbows and wrists inside a capsule of this radius
    # around the spine joints (Hips to Neck). Over 56 synthetic GT poses and the 10 library poses
    # those joints stay >= 0.124 m from the spine; a benchmark fit with the arms crossed behind
    # the back (s0009_p00 of /tmp/reg20, v2v 168 mm) had its elbows 0.04-0.07 m from it.
    weight_clearance: float = 100.0
    clearance_radius: float = 0.10
    # Betas prior: squared distance from the neutral 0.5 (phenotype units^2), per value.
    # Tried 0.1 against the fattening under loose clothes: the objective's floor (GT start, "pose"
    # and "refine", 8 scans) 16.2 -> 14.8 mm, but the benchmark /tmp/reg20 18.5 -> 20.0 mm and
    # /tmp/reg20b 31.2 -> 32.3 (0.3 and 1.0 pulled the floor's refine far from the GT betas).
    weight_betas: float = 0.01

    # -- optimisation -------------------------------------------------------------------
    stages: tuple[StageConfig, ...] = DEFAULT_STAGES
    # Finite-difference step for the betas Jacobian of the rest vertices and joints (the
    # body's shape is linearised around the current betas at each stage start).
    betas_fd_step: float = 0.05
    seed: int = 0
