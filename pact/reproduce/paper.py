"""The paper's MuSHR and Habitat numbers (Bonatti et al. 2022; docs/design.md), the one place they
are typed in; the report puts ours beside them (``TABLES`` picks a modality's set)."""

from __future__ import annotations

from dataclasses import dataclass

# Finetuning episode counts of the paper's tables (5500 = all its MuSHR data).
PAPER_SIZES = (100, 1000, 5500)

# Table "Localization ATE averaged over 30 trajectories (meters)" (the paper's name for our odometry
# head's task), MuSHR: size -> variant -> ATE.
H1_ODOMETRY_ATE = {
    100: {"scratch-F": 7.13, "scratch-T": 6.30, "pact-F": 5.51, "pact-T": 4.60},
    1000: {"scratch-F": 5.59, "scratch-T": 4.59, "pact-F": 4.21, "pact-T": 4.90},
    5500: {"scratch-F": 5.39, "scratch-T": 3.08, "pact-F": 4.09, "pact-T": 3.62},
}

# Table "Local map reconstruction performance MSE", MuSHR.
H1_MAPPING_MSE = {
    100: {"scratch-F": 0.566, "scratch-T": 0.425, "pact-F": 0.365, "pact-T": 0.503},
    1000: {"scratch-F": 0.47, "scratch-T": 0.182, "pact-F": 0.326, "pact-T": 0.167},
    5500: {"scratch-F": 0.43, "scratch-T": 0.143, "pact-F": 0.300, "pact-T": 0.134},
}

# Table "Joint multi-head training from scratch versus training from frozen PACT", MuSHR.
H2_JOINT = {
    100: {"joint": {"ate_m": 18.5, "map_mse": 0.59}, "pact-F": {"ate_m": 10.3, "map_mse": 0.40}},
    1000: {"joint": {"ate_m": 8.12, "map_mse": 0.31}, "pact-F": {"ate_m": 5.46, "map_mse": 0.25}},
    5500: {"joint": {"ate_m": 4.87, "map_mse": 0.22}, "pact-F": {"ate_m": 3.84, "map_mse": 0.21}},
}

# Table "Pre-training comparison", MuSHR (frozen representations, heads trained on top).
H3_OBJECTIVES = {
    "state": {"ate_m": 52.0, "map_mse": 0.609},
    "action": {"ate_m": 4.34, "map_mse": 0.331},
    "state+action": {"ate_m": 4.21, "map_mse": 0.326},
}

# Model size (figure only, no table): inference per step on an RTX 3090, and the qualitative result.
PAPER_LATENCY_S = {3: 0.016, 24: 0.023}
MODEL_SIZE_CLAIM = (
    "larger models have lower action-prediction loss on a static dataset, but crash earlier in "
    "closed loop because of their inference delay (metres until a crash over 150 deployments)"
)
SEQ_LEN_CLAIM = "longer sequences lead to lower action-prediction MAE (figure only); the paper uses K = 16"
PROMPT_CLAIM = (
    "with the same start pose, prompting the first 15 action tokens with straight driving keeps the car "
    "on straighter courses than prompts with turns (state-distribution heatmaps, figure only)"
)
CONVERGENCE_CLAIM = "pre-training offers a better starting point, even if training from scratch eventually surpasses it"

# Habitat (first-person RGB, 4 discrete actions, PointNav expert; ~840K tokens over 10 environments).
HABITAT_SIZES = (800, 2400, 4000, 8000)

# Table "Localization ATE averaged over 30 trajectories (meters)", Habitat.
HABITAT_H1_ODOMETRY_ATE = {
    800: {"scratch-F": 1.94, "scratch-T": 0.22, "pact-F": 2.64, "pact-T": 0.16},
    2400: {"scratch-F": 1.30, "scratch-T": 0.13, "pact-F": 1.72, "pact-T": 0.03},
    4000: {"scratch-F": 1.27, "scratch-T": 0.08, "pact-F": 1.47, "pact-T": 0.03},
    8000: {"scratch-F": 1.14, "scratch-T": 0.04, "pact-F": 1.01, "pact-T": 0.02},
}

# Table "Local map reconstruction performance MSE", Habitat.
HABITAT_H1_MAPPING_MSE = {
    800: {"scratch-F": 0.368, "scratch-T": 6.4e-4, "pact-F": 0.166, "pact-T": 5.2e-4},
    2400: {"scratch-F": 0.326, "scratch-T": 2.61e-4, "pact-F": 0.1, "pact-T": 2.78e-4},
    4000: {"scratch-F": 0.297, "scratch-T": 1.72e-4, "pact-F": 0.075, "pact-T": 1.98e-4},
    8000: {"scratch-F": 0.26, "scratch-T": 1.56e-4, "pact-F": 0.053, "pact-T": 1.78e-4},
}

# Table "Joint multi-head training from scratch versus training from frozen PACT", Habitat
# (the paper prints the 4000-episode frozen ATE as "0.0.126"; read as 0.126).
HABITAT_H2_JOINT = {
    800: {"joint": {"ate_m": 1.233, "map_mse": 0.173}, "pact-F": {"ate_m": 0.802, "map_mse": 0.055}},
    2400: {"joint": {"ate_m": 0.263, "map_mse": 0.023}, "pact-F": {"ate_m": 0.185, "map_mse": 0.010}},
    4000: {"joint": {"ate_m": 0.239, "map_mse": 0.016}, "pact-F": {"ate_m": 0.126, "map_mse": 0.008}},
    8000: {"joint": {"ate_m": 0.119, "map_mse": 0.007}, "pact-F": {"ate_m": 0.105, "map_mse": 0.006}},
}

# Table "Pre-training comparison", Habitat.
HABITAT_H3_OBJECTIVES = {
    "state": {"ate_m": 2.92, "map_mse": 0.596},
    "action": {"ate_m": 3.218, "map_mse": 0.110},
    "state+action": {"ate_m": 1.512, "map_mse": 0.053},
}
HABITAT_FT_GAP_CLAIM = (
    "the gap in performance between F and T is especially large for the Habitat environment, likely due "
    "to the high dimensionality of the image perception modality"
)


@dataclass(frozen=True)
class PaperTables:
    """One robot's sub-tables of the paper's Tables I-IV, and the rows ours are set against."""

    robot: str
    sizes: tuple[int, ...]  # the rows compared with our data sizes, smallest first (one per size)
    all_sizes: tuple[int, ...]  # every row the paper's tables have
    data: str  # the paper's dataset, in words
    tokens: float  # perception-action tokens of the paper's dataset, as it counts them (the report's "our share")
    h1_odometry_ate: dict[int, dict[str, float]]
    h1_mapping_mse: dict[int, dict[str, float]]
    h2_joint: dict[int, dict[str, dict[str, float]]]
    h3_objectives: dict[str, dict[str, float]]


MUSHR = PaperTables(
    "MuSHR", PAPER_SIZES, PAPER_SIZES, "~5500 episodes, ~3M perception-action tokens", 3e6,
    H1_ODOMETRY_ATE, H1_MAPPING_MSE, H2_JOINT, H3_OBJECTIVES,
)  # fmt: skip
# Our three rgb data sizes are in the ratio 1 : 3 : 9, so they face the 800 / 2400 / 8000 rows
# (1 : 3 : 10); the 4000 row has no counterpart.
HABITAT = PaperTables(
    "Habitat", (800, 2400, 8000), HABITAT_SIZES,
    "~10K episodes, ~840K perception-action tokens of 224x224 RGB and 4 discrete actions in 10 environments", 8.4e5,
    HABITAT_H1_ODOMETRY_ATE, HABITAT_H1_MAPPING_MSE, HABITAT_H2_JOINT, HABITAT_H3_OBJECTIVES,
)  # fmt: skip
TABLES = {"lidar": MUSHR, "rgb": HABITAT}
