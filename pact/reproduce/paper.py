"""The paper's MuSHR numbers (Bonatti et al. 2022, /work/shared/paper), the one place they are
typed in; the report puts ours beside them."""

from __future__ import annotations

# Finetuning episode counts of the paper's tables (5500 = all its MuSHR data).
PAPER_SIZES = (100, 1000, 5500)

# Table "Localization ATE averaged over 30 trajectories (meters)", MuSHR: size -> variant -> ATE.
H1_LOCALIZATION_ATE = {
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
