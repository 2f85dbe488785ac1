"""Multi-modal trajectory decoder (docs/design.md section 3.2, paper eqs. 2-3).

Nm x N trajectory queries (Nm commands x N modes), each tied to an anchor trajectory, cross-attend to the
scene queries: Q_traj = CrossAttn(Q_traj, Q_scene). Two heads read them: the residual trajectory head
T_hat = anchor + MLP_traj(Q_traj) and the score head c = MLP_s(Q_traj). The GT command then selects its
N modes (:func:`select_command`).

With ``model.ego_prior`` every command's modes sit on a prior trajectory P(ego status) read by an MLP from the
ego status alone, T_hat = P + anchor + MLP_traj(Q_traj), so that what the ego-status MLP row learns in seconds
the planner does not have to learn through the attention; the queries learn what the scene changes. P starts
at zero (its last layer is zero-initialised), so the planner starts as the one without it; k-means anchors are
centred per command first, so that P carries the mean motion and the anchors only the spread around it.
With ``model.ego_prior_mlp`` P also holds a trained ego-status MLP's plan for each command, frozen
(``prior_mlp``): the planner then starts as that MLP, and what it learns is what the scene adds to it.

Anchors are learned parameters or fixed k-means centres of training trajectories (``model/anchors.py``).
Both are stored as ``anchor_units``: the anchor in units of (trajectory_scale m, trajectory_scale m, 1 rad),
so that learned anchors move at the optimiser's step size in those units rather than in metres.

With ``model.route_input`` the planner appends its predicted route to the ego status, so the ego encoder and the
prior read both.

Dimensions: B batch, Nm commands, N modes, T waypoints, Ns scene queries, D width, E ego-status values.
Trajectories are (x, y, yaw) poses in the ego frame at t (x forward, y left), metres and radians.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from dynflowdrive.config import ModelConfig
from dynflowdrive.data.sample import COMMAND_NAMES
from dynflowdrive.model.ego_mlp import RECIPES, EgoMLP
from dynflowdrive.model.scene_encoder import attention_stack

NUM_COMMANDS = len(COMMAND_NAMES)  # Nm: 0 right, 1 left, 2 straight


def mlp(inputs: int, hidden: int, outputs: int) -> nn.Sequential:
    """Two-layer perceptron with a ReLU."""
    return nn.Sequential(nn.Linear(inputs, hidden), nn.ReLU(), nn.Linear(hidden, outputs))


def select_command(values: Tensor, command: Tensor) -> Tensor:
    """The rows of each sample's command.

    Args:
        values: (B, Nm, ...) per-command outputs.
        command: (B,) int64 in [0, Nm).
    Returns:
        (B, ...) the command's row.
    """
    if command.ndim != 1 or values.ndim < 2 or values.shape[0] != command.shape[0]:
        raise ValueError(f"values must be (B, Nm, ...) and command (B,), got {tuple(values.shape)} "
                         f"and {tuple(command.shape)}")
    # checked on the CPU only: on a GPU reading min / max would stall the stream in every forward, and an
    # out-of-range index fails in the indexing below anyway
    if command.device.type == "cpu" and command.numel() and (command.min() < 0 or command.max() >= values.shape[1]):
        raise ValueError(f"command must be in [0, {values.shape[1]}), got {command.tolist()}")
    return values[torch.arange(command.shape[0], device=command.device), command]


class TrajectoryDecoder(nn.Module):
    """Anchor-tied trajectory queries -> refined trajectories and scores for every command."""

    def __init__(self, config: ModelConfig, num_future: int, anchors: Tensor | None = None) -> None:
        """Build the decoder.

        Args:
            config: the model section.
            num_future: T waypoints.
            anchors: (Nm, N, T, 3) fixed anchors in metres / radians (k-means), or None for learned ones.
        """
        super().__init__()
        shape = (NUM_COMMANDS, config.num_modes, num_future, 3)
        scale = config.trajectory_scale
        self.register_buffer("unit", torch.tensor([scale, scale, 1.0]), persistent=False)  # (3,)
        if anchors is None:
            # Learned anchors start as a small random spread so the modes differ from the first step.
            self.anchor_units = nn.Parameter(torch.randn(shape) * 0.1)
        else:
            if tuple(anchors.shape) != shape:
                raise ValueError(f"anchors must be (Nm, N, T, 3) = {shape}, got {tuple(anchors.shape)}")
            anchor_units = anchors.float() / self.unit
            if config.ego_prior:  # the prior carries each command's mean motion, the anchors the spread around it
                anchor_units = anchor_units - anchor_units.mean(dim=1, keepdim=True)
            self.register_buffer("anchor_units", anchor_units)
        width, queries = config.width, NUM_COMMANDS * config.num_modes
        self.mode_embedding = nn.Parameter(torch.randn(queries, width) * 0.02)  # (Nm*N, D)
        self.anchor_encoder = mlp(num_future * 3, width, width)
        ego_inputs = config.ego_status_dim + 2 * config.route_input  # the ego status (and the predicted route)
        self.ego_encoder = mlp(ego_inputs, width, width) if config.ego_status else None
        self.ego_prior = mlp(ego_inputs, width, NUM_COMMANDS * num_future * 3) if config.ego_prior else None
        if self.ego_prior is not None:
            nn.init.zeros_(self.ego_prior[-1].weight)
            nn.init.zeros_(self.ego_prior[-1].bias)
        self.prior_mlp = None  # its weights come from model.ego_prior_mlp (build_planner) or the checkpoint
        if config.ego_prior_mlp:
            with torch.random.fork_rng(devices=[]):  # the other parts initialise as without it
                self.prior_mlp = EgoMLP(config.ego_status_dim, num_future, RECIPES["tuned"].hidden)
            self.prior_mlp.requires_grad_(False)
        self.layers = attention_stack(config, config.decoder_layers)
        self.trajectory_head = mlp(width, width, num_future * 3)
        self.score_head = mlp(width, width, 1)
        # with score_reads_trajectory the score head sees the pose sequence it scores, not only the query
        self.score_trajectory = mlp(num_future * 3, width, width) if config.score_reads_trajectory else None

    @property
    def anchors(self) -> Tensor:
        """(Nm, N, T, 3) anchor trajectories in metres / radians."""
        return self.anchor_units * self.unit

    def mlp_plans(self, ego_status: Tensor) -> Tensor:
        """The frozen ego-status MLP's plan for every command (B, Nm, T, 3), metres / radians (no gradient)."""
        batch = ego_status.shape[0]
        with torch.no_grad():
            plans = [self.prior_mlp(ego_status, torch.full((batch,), c, dtype=torch.long, device=ego_status.device))
                     for c in range(NUM_COMMANDS)]
        return torch.stack(plans, dim=1).float()

    def queries(self, batch: int, ego_status: Tensor | None) -> Tensor:
        """Initial trajectory queries (B, Nm*N, D): mode embedding + anchor encoding (+ ego status)."""
        anchor_code = self.anchor_encoder(self.anchor_units.flatten(0, 1).flatten(1))  # (Nm*N, D)
        queries = (self.mode_embedding + anchor_code).expand(batch, -1, -1)  # (B, Nm*N, D)
        if self.ego_encoder is not None:
            queries = queries + self.ego_encoder(ego_status)[:, None, :]  # (B, 1, D) to every query
        return queries

    def forward(self, scene: Tensor, ego_status: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """Trajectories and scores of every command's modes.

        Args:
            scene: (B, Ns, D) scene queries.
            ego_status: (B, E), required exactly when the model uses ego status.
        Returns:
            trajectories: (B, Nm, N, T, 3) refined poses, metres / radians.
            scores: (B, Nm, N) logits.
            queries: (B, Nm, N, D) the trajectory queries the heads read.
        """
        if scene.ndim != 3:
            raise ValueError(f"scene must be (B, Ns, D), got {tuple(scene.shape)}")
        batch = scene.shape[0]
        if (self.ego_encoder is None) != (ego_status is None):
            raise ValueError("ego_status must be given exactly when model.ego_status is true")
        if ego_status is not None and ego_status.shape != (batch, self.ego_encoder[0].in_features):
            raise ValueError(f"ego_status must be (B, E) = ({batch}, {self.ego_encoder[0].in_features}), "
                             f"got {tuple(ego_status.shape)}")
        queries = self.layers(self.queries(batch, ego_status), scene)  # (B, Nm*N, D)
        num_commands, num_modes, num_future = self.anchor_units.shape[:3]
        residual = self.trajectory_head(queries).float()  # (B, Nm*N, T*3)
        residual = residual.reshape(batch, num_commands, num_modes, num_future, 3)  # (B, Nm, N, T, 3)
        trajectories = self.anchors + residual * self.unit  # eq. 3: T_hat = T + MLP_traj(Q_traj)
        if self.ego_prior is not None:
            prior = self.ego_prior(ego_status).float().reshape(batch, num_commands, 1, num_future, 3)
            trajectories = trajectories + prior * self.unit  # every mode of a command on its prior P
        if self.prior_mlp is not None:
            trajectories = trajectories + self.mlp_plans(ego_status[:, :self.prior_mlp.status_dim])[:, :, None]
        score_input = queries
        if self.score_trajectory is not None:  # the mode's poses in units, detached: L_score does not move them
            units = (trajectories.detach() / self.unit).reshape(batch, num_commands * num_modes, num_future * 3)
            score_input = queries + self.score_trajectory(units.to(queries.dtype))
        scores = self.score_head(score_input).float().reshape(batch, num_commands, num_modes)  # (B, Nm, N)
        return trajectories, scores, queries.reshape(batch, num_commands, num_modes, -1)


def mode_features(queries: Tensor, trajectories: Tensor, unit: Tensor) -> Tensor:
    """What the second-stage heads read of a mode, detached: its query and its poses in units of ``unit`` (3,).

    Args: queries (..., D); trajectories (..., T, 3). Returns: (..., D + 3T).
    """
    poses = (trajectories.detach() / unit).flatten(-2).to(queries.dtype)
    return torch.cat([queries.detach(), poses], dim=-1)


class SecondStageHead(nn.Module):
    """A head fitted after the steps on the frozen planner (:class:`RefineHead`, :class:`PdmHead`): a two-layer
    MLP on a mode's query and poses (:func:`mode_features`) whose last layer starts at zero, frozen while the
    planner trains (no loss reaches it; the optimiser and DDP leave it out)."""

    def __init__(self, width: int, num_future: int, scale: float, outputs: int, inputs: int | None = None) -> None:
        """Args: width: D; num_future: T; scale: trajectory_scale, metres per unit of x and y; outputs: its width;
        inputs: the MLP's input width (default D + 3T, :func:`mode_features`)."""
        super().__init__()
        self.register_buffer("unit", torch.tensor([scale, scale, 1.0]), persistent=False)  # (3,)
        self.net = mlp(width + num_future * 3 if inputs is None else inputs, width, outputs)
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)
        self.requires_grad_(False)  # its stage alone fits it


class RefineHead(SecondStageHead):
    """``model.refine``: the chosen mode's query and poses -> a residual to its poses (docs/design.md 3.2).

    Its parameters are frozen while the planner trains (no loss reaches them; the optimiser and DDP leave them
    out), so the planner's steps are those of the planner without it. ``train/refine_stage.py`` then fits it
    on the frozen planner, on the features it reads, detached. Its last layer starts at zero: an unfitted head
    plans the chosen mode.
    """

    def __init__(self, width: int, num_future: int, scale: float) -> None:
        """Args: width: D; num_future: T; scale: trajectory_scale, metres per unit of x and y."""
        super().__init__(width, num_future, scale, num_future * 3)

    def inputs(self, queries: Tensor, trajectories: Tensor, chosen: Tensor) -> tuple[Tensor, Tensor]:
        """What the head reads, detached. Args: queries (B, N, D); trajectories (B, N, T, 3); chosen (B,) int64
        mode. Returns: features (B, D + 3T), the chosen mode's query and poses in units; base (B, T, 3) its poses."""
        rows = torch.arange(len(chosen), device=chosen.device)
        base = trajectories[rows, chosen]  # (B, T, 3)
        return mode_features(queries[rows, chosen], base, self.unit), base.detach()

    def refine(self, features: Tensor, base: Tensor) -> Tensor:
        """The refined poses (B, T, 3) from :meth:`inputs`' features and base."""
        return base + self.net(features).float().reshape(base.shape) * self.unit

    def forward(self, queries: Tensor, trajectories: Tensor, chosen: Tensor) -> Tensor:
        """Args: queries (B, N, D); trajectories (B, N, T, 3); chosen (B,) int64 mode. Returns: (B, T, 3) poses."""
        return self.refine(*self.inputs(queries, trajectories, chosen))


PDM_SUBSCORES = ("nc", "dac", "ttc", "ep", "c")  # what model.pdm_target: subscores predicts, in this order
PDM_TARGETS = ("pdms", "best", "subscores")


def route_offsets(trajectories: Tensor, route: Tensor, scale: float) -> Tensor:
    """The distance of each pose to the route polyline, in units of ``scale`` metres.

    Args:
        trajectories: (..., N, T, 3) poses.
        route: (..., P, 2) route points in the same frame, P >= 2.
        scale: metres per unit of the result.
    Returns:
        (..., N, T) the distance from each pose's (x, y) to the nearest segment of the route.
    """
    points = trajectories[..., :2].detach().float()  # (..., N, T, 2)
    start, end = route[..., :-1, :].detach().float(), route[..., 1:, :].detach().float()  # (..., P-1, 2)
    start, end = start[..., None, None, :, :], end[..., None, None, :, :]  # (..., 1, 1, P-1, 2)
    segment = end - start
    along = ((points[..., None, :] - start) * segment).sum(-1) / segment.pow(2).sum(-1).clamp_min(1e-9)
    nearest = start + along.clamp(0.0, 1.0)[..., None] * segment  # (..., N, T, P-1, 2)
    return (points[..., None, :] - nearest).norm(dim=-1).amin(dim=-1) / scale


class PdmHead(SecondStageHead):
    """``model.pdm_head``: what the PDM simulator would make of each of the command's modes (docs/design.md 3.2).

    It reads each mode's query and poses (with ``model.route_input`` also each pose's distance to the predicted
    route), and with ``model.pdm_reads: scene`` also what a cross-attention from that mode to the scene queries
    finds. What it predicts is ``model.pdm_target``:

    - ``pdms``: the logit of the mode's PDM score (binary cross-entropy against it);
    - ``best``: a logit per mode, trained by cross-entropy toward the mode(s) the simulator rates best (one target,
      ties shared);
    - ``subscores``: the logits of NC, DAC, TTC, EP and C (soft multi-target labels, as Hydra-MDP distils its
      scorer), composed into PDMS = NC · DAC · (5 EP + 5 TTC + 2 C) / 12.

    The plan is the mode with the largest ``log softmax(score) + weight * rating``, the rating being the log of
    the predicted PDMS (``best``: the log softmax of its logits over the modes): the score head's belief that the
    mode is the closest to the expert, tilted toward the modes the simulator would score well. Like
    :class:`RefineHead` it is frozen while the planner trains (``train/pdm_stage.py`` fits it after the steps),
    and its last layer starts at zero: an unfitted head rates every mode alike, so the choice is the score head's.
    """

    def __init__(self, width: int, num_future: int, scale: float, weight: float, target: str = "pdms",
                 reads: str = "mode", route: bool = False, heads: int = 4, tracked: bool = False) -> None:
        """Args: width: D; num_future: T; scale: trajectory_scale, metres per unit of x and y; weight: pdm_weight;
        target: pdm_target; reads: pdm_reads (mode or scene); route: the planner predicts a route (its offsets
        are read); heads: the scene attention's heads; tracked: the head also reads where the ego would drive
        each mode (``model.pdm_tracked``)."""
        if target not in PDM_TARGETS:
            raise ValueError(f"target must be one of {PDM_TARGETS}, got {target!r}")
        features = width + num_future * (3 + route) * (1 + tracked)
        outputs = len(PDM_SUBSCORES) if target == "subscores" else 1
        super().__init__(width, num_future, scale, outputs, features + width * (reads == "scene"))
        self.weight, self.target, self.route, self.tracked = weight, target, route, tracked
        self.scene_attention = self.scene_embed = None
        if reads == "scene":
            self.scene_embed = nn.Linear(features, width)
            self.scene_attention = nn.MultiheadAttention(width, heads, batch_first=True)
        self.requires_grad_(False)  # its stage alone fits it

    @property
    def reads_scene(self) -> bool:
        """Whether the head attends to the scene queries (``model.pdm_reads: scene``)."""
        return self.scene_attention is not None

    def inputs(self, queries: Tensor, trajectories: Tensor, route: Tensor | None = None,
               tracked: Tensor | None = None) -> Tensor:
        """Args: queries (B, N, D); trajectories (B, N, T, 3); route (B, P, 2), given exactly when the head reads
        it; tracked (B, N, T, 3), where the ego would drive each mode, given exactly when the head reads it.
        Returns: (B, N, F) every mode's features: query, poses in units (, distances to the route) (, the same of
        the tracked poses)."""
        features = mode_features(queries, trajectories, self.unit)
        if self.route != (route is not None):
            raise ValueError("route must be given exactly when the PDM head reads the route (model.route_input)")
        if self.tracked != (tracked is not None):
            raise ValueError("tracked must be given exactly when the PDM head reads it (model.pdm_tracked)")
        parts = [features]
        if route is not None:
            parts.append(route_offsets(trajectories, route, float(self.unit[0])).to(features.dtype))
        if tracked is not None:
            parts.append((tracked.detach() / self.unit).flatten(-2).to(features.dtype))
            if route is not None:
                parts.append(route_offsets(tracked, route, float(self.unit[0])).to(features.dtype))
        return torch.cat(parts, dim=-1)

    def logits(self, features: Tensor, scene: Tensor | None = None) -> Tensor:
        """The head's logits from :meth:`inputs`' features (B, N, F) (and the scene queries (B, Ns, D), detached,
        with ``reads_scene``): (B, N) for the targets pdms and best, (B, N, 5) for subscores."""
        if self.reads_scene:
            if scene is None:
                raise ValueError("this PDM head reads the scene queries (model.pdm_reads: scene): pass scene")
            memory = scene.detach().to(features.dtype)
            attended, _ = self.scene_attention(self.scene_embed(features), memory, memory, need_weights=False)
            features = torch.cat([features, attended], dim=-1)
        raw = self.net(features).float()
        return raw if self.target == "subscores" else raw[..., 0]

    def rating(self, logits: Tensor) -> Tensor:
        """(B, N) the log of each mode's predicted PDMS (``best``: the log softmax over the modes) from logits."""
        if self.target == "best":
            return torch.log_softmax(logits, dim=1)
        if self.target == "pdms":
            return nn.functional.logsigmoid(logits)
        return composed_log_pdms(logits)

    def safety(self, logits: Tensor) -> Tensor:
        """(...,) how safe the head rates a trajectory: log NC + log DAC for ``subscores``, else its raw logit
        (comparable between two trajectories of one sample)."""
        if self.target == "subscores":
            return nn.functional.logsigmoid(logits[..., :2]).sum(-1)
        return logits

    def choose(self, scores: Tensor, features: Tensor, scene: Tensor | None = None) -> Tensor:
        """(B,) int64 the chosen mode of each sample, from the score logits (B, N), :meth:`inputs`' features and
        (with ``reads_scene``) the scene queries."""
        tilt = self.weight * self.rating(self.logits(features, scene))
        return (torch.log_softmax(scores.float(), dim=1) + tilt).argmax(dim=1)


def composed_log_pdms(logits: Tensor) -> Tensor:
    """log PDMS = log NC + log DAC + log((5 EP + 5 TTC + 2 C) / 12) from sub-score logits (..., 5) in the order
    of PDM_SUBSCORES (NavSim v1.1's weights; DDC weighs 0)."""
    nc, dac, ttc, ep, c = logits.unbind(-1)
    logsig = nn.functional.logsigmoid
    weighted = (5 * torch.sigmoid(ep) + 5 * torch.sigmoid(ttc) + 2 * torch.sigmoid(c)) / 12
    return logsig(nc) + logsig(dac) + torch.log(weighted.clamp_min(1e-12))
