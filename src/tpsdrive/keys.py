"""The keys of every dict that crosses a module boundary: batches, model outputs, planner inputs, caches.

One module on the floor (it imports nothing), so a producer and its consumers name a key the same way and a
renamed key is one edit. Shapes are those of a batch of B samples; N world cells, L code levels. The
strings are part of file formats where noted (safetensors caches): change them only with a format version.
`tests/test_keys.py` fails on a string literal of these values used as a dict key anywhere else in src/.
"""

from __future__ import annotations

# --- the one loss key: every trainable module's forward returns {LOSS: () tensor, ...} (training/loop.py) ---
OUT_LOSS = "loss"

# --- frame batches (data/datasets.py: Stage 0 / 1) ---
BEV = "bev"  # (B, C, H, W) float32, ego frame at t
BOXES = "boxes"  # list of B `Boxes`
TOKENS = "tokens"  # list of B sample tokens
INDEX = "index"  # (B,) int64 index into the dataset

# --- CenterPoint head (perception/centerpoint.py): outputs of forward, targets of build_targets, losses ---
HEATMAP = "heatmap"  # outputs: (B, K, H', W') logits; targets: (B, K, H', W') Gaussian in [0, 1]
REGRESSION = "regression"  # outputs: (B, R=10, H', W'); targets: (B, max_objects, R) at object cells
INDICES = "indices"  # targets: (B, max_objects) int64, flat output-grid cell index row * W' + col
BOX_MASK = "mask"  # targets: (B, max_objects) bool, True for real objects
CLASS_INDEX = "class_index"  # targets: (B, max_objects) int64, head channel (index into config.classes)
LOSS_HEATMAP = "loss_heatmap"
LOSS_BOX = "loss_box"

# --- tokenizer (tokenizer/model.py): outputs of forward ---
OUT_RECONSTRUCTION = "reconstruction"  # (B, C, H, W)
OUT_CODES = "codes"  # (B, l, H', W') int64
OUT_QUANTIZED = "quantized"  # (B, D', H', W') sum of the l levels, as the decoder saw it
OUT_EMBEDDING = "embedding"  # (B, D', H', W') encoder output e
OUT_REC_LOSS = "rec_loss"  # () MSE
OUT_VQ_LOSS = "vq_loss"  # () sum over levels (0 in "ema" mode)
OUT_COMMIT_LOSS = "commit_loss"  # () sum over levels, unweighted
OUT_VQ_LOSS_PER_LEVEL = "vq_loss_per_level"  # (l,)
OUT_COMMIT_LOSS_PER_LEVEL = "commit_loss_per_level"  # (l,)
OUT_PERPLEXITY = "perplexity"  # (l,)
OUT_USAGE = "usage"  # (l,) fraction of codes used in the batch
OUT_RESTARTED = "restarted"  # (l,) codes restarted by this call

# --- SFT samples (data/sft_dataset.py; also the prompt batch's names for the same arrays) ---
SEQUENCE = "sequence"  # one sample's token ids (T,)
RESIDUAL_CODES = "residual_codes"  # (B, L-1, N) future residual codes
CURRENT_RESIDUAL_CODES = "current_residual_codes"  # (B, L-1, N) B_t's residual codes
CURRENT_MOTION = "current_motion"  # (B, n_motion) float: B_t's ego-motion planes' values (vlm/motion_inputs.py)
TRAJECTORY, TRAJECTORY_VALID = "trajectory", "trajectory_valid"  # (B, 8, 3) ego frame at t; (B, 8) bool
EGO_STATUS = "ego_status"  # (B, 5) `EgoKinematics.vector()`
COMMAND = "command"  # (B,) int64 navigation command index (also the planner's keyword input)

# --- prompt batches (vlm/prompt.py PromptBuilder.collate; transformers' names where transformers reads them) ---
INPUT_IDS = "input_ids"
ATTENTION_MASK = "attention_mask"
LABELS = "labels"
PIXEL_VALUES = "pixel_values"
IMAGE_GRID_THW = "image_grid_thw"
PREFIX_LEN = "prefix_len"
SCENE_POSITIONS, SCENE_MASK = "scene_positions", "scene_mask"
WORLD_POSITIONS = "world_positions"
ACTION_POSITIONS, ACTION_MASK = "action_positions", "action_mask"
MARKER_POSITIONS, MARKER_MASK = "marker_positions", "marker_mask"
COND_POSITIONS, COND_MASK = "cond_positions", "cond_mask"

# --- the world model (vlm/model.py TPSDriveModel.forward; () tensors, always all of them) ---
OUT_L_SCENE = "l_scene"
OUT_L_WORLD = "l_world"
OUT_L_WORLD_PRIMARY = "l_world_primary"
OUT_L_WORLD_RESIDUAL = "l_world_residual"
OUT_L_PLAN = "l_plan"
OUT_L_MARKERS = "l_markers"

# --- the diffusion planner (planner/diffusion.py): its keyword inputs besides f_t, and its outputs ---
PLANNER_EGO = "ego"  # (B, ego_dim) raw ego status
PLANNER_SEGMENTS = "segments"  # (B, S) int64 segment of each memory token
# (and COMMAND)
OUT_PER_SAMPLE_LOSS = "per_sample_loss"  # (B,) denoising MSE of each sample, unweighted

# --- the planner fit's condition cache (training/planner_fit.py; COND and COND_CACHE_MASK are stored in
#     conditions.safetensors) and its batches (+ PLANNER_SEGMENTS, TRAJECTORY, PLANNER_EGO, COMMAND) ---
COND = "cond"  # (M, S, D) float32 f_t, packed [world, scene, action] and padded at the end
COND_CACHE_MASK = "mask"  # (M, S) bool
VALID = "valid"  # (B, 8) bool trajectory validity
