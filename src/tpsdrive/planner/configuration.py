"""Configuration of the conditional diffusion planner (paper Sec. 3.3, "Action Generation").

The planner denoises a trajectory of `horizon` poses conditioned on the VLM hidden states
f_t = [h_world, h_scene, h_action] (B, S, cond_dim). One config drives the network, the
training noise scheduler (diffusers' DDPM) and the few-step inference scheduler (DDIM):
`scheduler_kwargs()` is the single place their shared settings come from, so the two never
disagree on the noise schedule they assume.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from ..constants import NAVSIM_FUTURE_STEPS
from .smoothing import POLICY_SMOOTHINGS

BETA_SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2")
PREDICTION_TYPES = ("epsilon", "sample")
PRIORS = ("none", "cv_yaw_rate", "ego_mlp", "condition")
PRIOR_POOLS = ("scene_action", "scene_action_world")
POLICY_NOISES = ("zeros", "per_sample")
POLICY_HEADINGS = ("planned", "waypoints")
PLAN_CHECKS = ("none", "bev")
TIMESTEP_SPACINGS = ("leading", "trailing", "linspace")


@dataclass(frozen=True)
class PlannerConfig:
    """Denoising Transformer eps_theta(tau^k, k, f_t) and its diffusion schedule.

    cond_dim: hidden size of the VLM whose hidden states condition the planner (f_t is
        (B, S, cond_dim)); set it from the backbone's `config.hidden_size`.
    horizon: poses of the trajectory, 0.5 s apart (8 = 4 s, NAVSIM's horizon; the nuScenes
        metrics read the first 6).
    d_model: width of the denoising Transformer (pose tokens and projected condition).
    n_layers: Transformer decoder layers (self-attention over pose tokens, cross-attention
        to f_t, feed-forward; pre-norm).
    n_heads: attention heads of every layer; must divide `d_model`.
    ffn_mult: feed-forward width is ffn_mult * d_model.
    dropout: dropout of attention and feed-forward blocks during training (`sample` always
        runs the network in eval mode, so sampling is a function of its noise alone).
    num_train_timesteps: K, diffusion steps of the forward (noising) process; training draws
        k uniformly from {0, ..., K - 1} (diffusers' 0-based indices).
    num_inference_steps: DDIM steps of `sample` (few-step inference); <= K.
    beta_schedule: diffusers' name of the beta_k schedule. "squaredcos_cap_v2" (the cosine
        schedule, diffusion_policy's choice for K = 100) keeps a useful signal level at every
        step of a short schedule; "linear" / "scaled_linear" use `beta_start` / `beta_end`.
    beta_start: beta_1 of the "linear" / "scaled_linear" schedules (ignored by the cosine one).
    beta_end: beta_K of the "linear" / "scaled_linear" schedules (ignored by the cosine one).
    prediction_type: what the network predicts: "epsilon" (the noise, Eq. 5 of the paper) or
        "sample" (the clean normalised trajectory tau^0). Measured on the fixed batch of
        tests/test_planner.py: DDIM samples land 1.1 m from their targets after 300 Adam steps
        with "epsilon" (~0.4 m after 1000), 0.17 m after 200 with "sample" -- the noise loss
        is dominated by the low-noise steps, which matter least for where a sample lands.
        Presets with a small training budget may prefer "sample".
    clip_sample: clip the predicted clean sample to [-clip_sample_range, clip_sample_range]
        at every denoising step. The normaliser maps the training trajectories onto exactly
        [-1, 1] (min/max), so range 1 keeps samples inside the box the data spanned.
    clip_sample_range: see `clip_sample`; > 0.
    timestep_spacing: how the inference steps are picked among the K training steps.
        "trailing" (default) starts DDIM at k = K - 1, where the cosine schedule has
        alpha_bar = 2e-7, i.e. pure noise, as the initial N(0, I) draw assumes; "leading"
        with K = 100, 10 steps would start at k = 90 (alpha_bar = 0.02, a mismatch).
    eta: default DDIM eta of `sample` (0 = deterministic DDIM, 1 = DDPM-like variance);
        Stage 3 rollouts pass eta > 0 (or use scheduler="ddpm") for stochastic trajectories.
    ego_dim: 0 (default: the condition is f_t alone), or the width of the ego kinematics the
        planner also reads (5 = vx, vy, ax, ay, yaw rate; TPS-Drive*, the ego-status
        variant): they are standardised with statistics fitted beside the trajectory
        normaliser and embedded (MLP) as one more memory token after f_t.
    num_commands: 0 (the paper's form: the navigation command reaches the planner only through
        the VLM's hidden states of the prompt), or the number of navigation commands (3: left,
        straight, right): the command id is embedded (a learned table) as one more memory token,
        as UniAD's, VAD's and DiffusionDrive's planning heads read it. Measured on the demo
        world (seed 0, synthetic_val): without it TPS-Drive* turned in none of the 22 turning
        PDM scenes (EPDMS 0 on every one, as constant velocity); the demo with it scored EPDMS
        52.9 against 50.5 without (README, "What `make demo` gets").
    train_noise_samples: m, noisings of every trajectory per training step (independent
        noise and k; the per-sample loss is their mean). The planner is detached from the
        VLM, so m > 1 multiplies its training signal for the cost of m small forward passes
        of the denoiser, not of the backbone.
    grid: (H', W') of the world-state cells at the head of f_t, or (0, 0). (0, 0) (the paper's
        form): f_t is an unordered set of hidden states, all projected alike. (H', W'): the
        first H' W' rows of f_t are the world states in raster order and every memory token
        carries where it comes from -- a learned segment embedding (world / scene / action /
        ego) and, for world tokens, learned row and column embeddings -- so the planner can
        tell the state of the cell ahead of the ego from one behind it. The caller then passes
        `segments` (B, S) (SEGMENT_WORLD / SEGMENT_SCENE / SEGMENT_ACTION per row of f_t).
    world_pool: k, with `grid` set: the world states are patchified k x k (a learned strided
        convolution, as ViT patchifies pixels) into (H'/k) (W'/k) memory tokens with the
        patches' row / column embeddings; 1 = one memory token per cell. k must divide H' and
        W' (it is ignored without a grid). The cross-attention's key / value projections over 625 cells dominate a planner
        step (measured: 3.6 s for a batch of 64 with 730 memory tokens, 0.6 s with 130, one
        CPU thread), and a planner fitted to convergence needs thousands of steps.
    prior: "none" (the network denoises the trajectory itself), or "cv_yaw_rate" (used only
        with ego_dim > 0, i.e. by the ego-status variant; without kinematics there is nothing to
        roll out and the planner denoises the trajectory itself): it denoises the RESIDUAL tau - tau_prior to the constant-velocity +
        yaw-rate rollout of the current kinematics (planner/kinematic.py, which the baseline uses too:
        positions on the arc, heading = yaw rate x t), so an untrained planner already plans
        the ego-status prior and training learns the corrections (issue 13's "a residual to
        the ego-status prior"). The normaliser is fitted on the residuals. "ego_mlp" (also with
        ego_dim > 0 only): the prior is a learned MLP of the standardised kinematics and the
        command (`planner.prior.EgoPriorMLP`: the ego-status MLP baseline's model, with the
        heading), fitted full-batch on the training trajectories by `fit_normalizer` and frozen,
        so the planner starts from that baseline's plan and learns what f_t adds.
        "condition" (any variant; no ego status): the prior is a linear map of the mean of f_t's scene
        and action states (see `prior_pool`) and the command (`planner.prior.ConditionPrior`), fitted by ridge regression
        on the planner fit's cached training conditions (so it needs `stage2.planner_fit`) and frozen;
        the normaliser is refitted on the residuals then. Zero until that fit: the SFT phase denoises
        the poses themselves.
    prior_pool: what the "condition" prior reads: "scene_action" (the mean of f_t's scene and action states),
        or "scene_action_world" (that mean and, concatenated, the mean of the world states: the forecast map's
        summary; needs `grid`, whose segments tell the world states apart). Measured on the learn preset's
        world 0 (CAN-bus model, the prior alone, cubic projection, synthetic_val): EPDMS 71.6 -> 75.8, L2
        0.51 -> 0.50 m (README, *Does it learn?*).
    residual_scale: s in [0, 1], with a prior: `sample` returns prior + s * (the denoised residual), so
        s = 1 (default) is the planner as trained, s = 0 the prior alone, between them a shrunk correction.
        Training and the fit are unchanged (the denoiser always learns the full residual); Stage 3's rollouts
        plan through `sample` too (with s = 0 their plans differ only through the decoded condition).
    prior_hidden: width of the "ego_mlp" prior's two hidden layers (the baseline's: 64).
    prior_fit_steps: full-batch Adam steps of the "ego_mlp" prior's fit (the baseline's: 500).
    policy_noise: the initial noise tau^K of the DETERMINISTIC policy (`TPSDrive.plan` without a
        generator, what every evaluation scores): "zeros" (the centre of N(0, I): the plan is a
        function of the condition alone, so the plans of consecutive keyframes differ only as
        their conditions do), or "per_sample" (a draw seeded by the sample token: consecutive
        plans get independent noise). "zeros" was chosen after the first demo run with
        "per_sample" scored NAVSIM v2's extended comfort (EC: the plan against the one made 0.5 s
        earlier) at 37.5 on synthetic_val, below constant velocity's 56.2; the next run with
        "zeros" scored 35.9, so the plans' jumps come from their conditions, not the noise.
    policy_smoothing: every plan `TPSDrive.plan` returns as sampled ("none", the paper's form) or
        projected onto polynomials in time through the ego ("cubic": constant jerk; "quadratic"),
        heading as planned, by `planner.smoothing.polynomial_projection`: the waypoint wiggle of
        the sampled plan, not its course, is what failed EC (measured: planner/smoothing.py).
        Training, the planner fit and Stage 3's rollouts are unchanged.
    policy_heading: the headings of every plan `TPSDrive.plan` returns: "planned" (the denoiser's / prior's own,
        after `policy_smoothing`; the paper's form) or "waypoints" (recomputed from consecutive waypoints by
        `eval.planning.heading_from_waypoints`, 0 below 1 m of displacement: how the baselines get theirs, so
        the PDM footprint follows the course the plan drives). Training is unchanged.
    plan_check: "none" (the paper: the plan is the planner's sample) or "bev": `TPSDrive.plan` checks candidates
        against the BEV at t and keeps the one that fails fewest checks, nearest the preferred plan
        (planner/bev_check.py; a raster BEV only). Training is unchanged.
    check_scales: the residual scales of the check's other candidates (the preferred plan is the one at
        `residual_scale`); each in [0, 1]. All come from one denoising run.
    check_yaw_rates: extra constant yaw rates (rad/s) each candidate is also turned by (`bev_check.perturbed`).
    check_paces: paces in (0, 1) each candidate is also driven at along its own path (slower).
    check_collision_horizon_s: the check tests collisions up to this time (s; > 0; 4 = the whole plan): the
        agents' constant velocity is a guess that grows worse with time; the road check always spans the plan.
    detach_condition: when True (the paper: the planner is trained "independently of the
        backbone"), `forward` detaches f_t so L_plan trains the planner only; False lets
        L_plan back-propagate into the VLM (end to end).
    """

    cond_dim: int = 2048
    horizon: int = NAVSIM_FUTURE_STEPS
    d_model: int = 256
    n_layers: int = 4
    n_heads: int = 8
    ffn_mult: int = 4
    dropout: float = 0.1
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    beta_schedule: str = "squaredcos_cap_v2"
    beta_start: float = 1e-4
    beta_end: float = 0.02
    prediction_type: str = "epsilon"
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    timestep_spacing: str = "trailing"
    eta: float = 0.0
    ego_dim: int = 0
    num_commands: int = 0
    train_noise_samples: int = 1
    grid: tuple[int, int] = (0, 0)
    world_pool: int = 1
    prior: str = "none"
    prior_pool: str = "scene_action"
    residual_scale: float = 1.0
    prior_hidden: int = 64
    prior_fit_steps: int = 500
    policy_noise: str = "zeros"
    policy_smoothing: str = "none"
    policy_heading: str = "planned"
    plan_check: str = "none"
    check_scales: tuple[float, ...] = ()
    check_yaw_rates: tuple[float, ...] = ()
    check_paces: tuple[float, ...] = ()
    check_collision_horizon_s: float = 4.0
    detach_condition: bool = True

    def __post_init__(self) -> None:
        for name in ("ego_dim", "num_commands"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"PlannerConfig: {name}={value!r} must be an integer >= 0")
        for name in ("cond_dim", "horizon", "d_model", "n_layers", "n_heads", "ffn_mult",
                     "num_train_timesteps", "num_inference_steps", "train_noise_samples", "prior_hidden",
                     "prior_fit_steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"PlannerConfig: {name}={value!r} must be an integer >= 1")
        if self.d_model % self.n_heads:
            raise ValueError(f"PlannerConfig: {self.n_heads=} must divide {self.d_model=}")
        if self.num_inference_steps > self.num_train_timesteps:
            raise ValueError(f"PlannerConfig: {self.num_inference_steps=} must be <= {self.num_train_timesteps=}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"PlannerConfig: {self.dropout=} must be in [0, 1)")
        if self.beta_schedule not in BETA_SCHEDULES:
            raise ValueError(f"PlannerConfig: {self.beta_schedule=} must be one of {BETA_SCHEDULES}")
        if not 0.0 < self.beta_start < self.beta_end < 1.0:
            raise ValueError(f"PlannerConfig: {self.beta_start=} and {self.beta_end=} must satisfy 0 < start < end < 1")
        if self.prediction_type not in PREDICTION_TYPES:
            raise ValueError(f"PlannerConfig: {self.prediction_type=} must be one of {PREDICTION_TYPES}")
        if not self.clip_sample_range > 0:
            raise ValueError(f"PlannerConfig: {self.clip_sample_range=} must be > 0")
        if self.timestep_spacing not in TIMESTEP_SPACINGS:
            raise ValueError(f"PlannerConfig: {self.timestep_spacing=} must be one of {TIMESTEP_SPACINGS}")
        if not 0.0 <= self.eta <= 1.0:
            raise ValueError(f"PlannerConfig: {self.eta=} must be in [0, 1]")
        object.__setattr__(self, "grid", tuple(int(g) for g in self.grid))
        if len(self.grid) != 2 or min(self.grid) < 0 or (0 in self.grid and self.grid != (0, 0)):
            raise ValueError(f"PlannerConfig: grid={self.grid} must be (H', W') >= 1, or (0, 0) for no cell layout")
        if isinstance(self.world_pool, bool) or not isinstance(self.world_pool, int) or self.world_pool < 1:
            raise ValueError(f"PlannerConfig: world_pool={self.world_pool!r} must be an integer >= 1")
        if self.grid != (0, 0) and (self.grid[0] % self.world_pool or self.grid[1] % self.world_pool):
            raise ValueError(f"PlannerConfig: world_pool={self.world_pool} must divide both sides of grid={self.grid}")
        if self.policy_noise not in POLICY_NOISES:
            raise ValueError(f"PlannerConfig: policy_noise={self.policy_noise!r} must be one of {POLICY_NOISES}")
        if self.policy_smoothing not in POLICY_SMOOTHINGS:
            raise ValueError(f"PlannerConfig: policy_smoothing={self.policy_smoothing!r} must be one of "
                             f"{POLICY_SMOOTHINGS}")
        if self.policy_heading not in POLICY_HEADINGS:
            raise ValueError(f"PlannerConfig: policy_heading={self.policy_heading!r} must be one of {POLICY_HEADINGS}")
        if self.prior not in PRIORS:
            raise ValueError(f"PlannerConfig: prior={self.prior!r} must be one of {PRIORS}")
        if self.prior_pool not in PRIOR_POOLS:
            raise ValueError(f"PlannerConfig: prior_pool={self.prior_pool!r} must be one of {PRIOR_POOLS}")
        if self.prior_pool == "scene_action_world" and self.grid == (0, 0):
            raise ValueError("PlannerConfig: prior_pool='scene_action_world' needs grid=(H', W') to tell the world "
                             "states apart; got grid=(0, 0)")
        if isinstance(self.residual_scale, bool) or not 0.0 <= self.residual_scale <= 1.0:
            raise ValueError(f"PlannerConfig: residual_scale={self.residual_scale!r} must be a number in [0, 1]")
        if self.plan_check not in PLAN_CHECKS:
            raise ValueError(f"PlannerConfig: plan_check={self.plan_check!r} must be one of {PLAN_CHECKS}")
        for name, ok, what in (("check_scales", lambda v: 0.0 <= v <= 1.0, "in [0, 1]"),
                               ("check_yaw_rates", lambda v: abs(v) <= 1.0, "in [-1, 1] rad/s"),
                               ("check_paces", lambda v: 0.0 < v < 1.0, "in (0, 1)")):
            values = getattr(self, name)
            if not isinstance(values, (list, tuple)) or not all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) and ok(v) for v in values):
                raise ValueError(f"PlannerConfig: {name}={values!r} must be a list of numbers {what}")
            object.__setattr__(self, name, tuple(float(v) for v in values))
        if isinstance(self.check_collision_horizon_s, bool) or not (
                isinstance(self.check_collision_horizon_s, (int, float)) and self.check_collision_horizon_s > 0):
            raise ValueError(f"PlannerConfig: check_collision_horizon_s={self.check_collision_horizon_s!r} must be a "
                             "number > 0 (seconds)")

    def scheduler_kwargs(self) -> dict:
        """Settings shared by the DDPM (training, stochastic sampling) and DDIM schedulers."""
        names = ("num_train_timesteps", "beta_schedule", "beta_start", "beta_end", "prediction_type",
                 "clip_sample", "clip_sample_range", "timestep_spacing")
        return {name: getattr(self, name) for name in names}

    def to_dict(self) -> dict:
        return asdict(self)
