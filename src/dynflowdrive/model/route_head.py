"""The route ahead from the scene queries (docs/design.md sections 3.2 and 4).

The planner's scene queries are trained only through the trajectory and score losses; this head asks them to
carry the road's geometry too, which the cameras show (lane markings, kerbs, junction arms). It reads the
scene queries' mean and the command (which names the branch at a junction) and predicts the route
centreline's P points, 2 m apart, in the ego frame. With ``loss.route_weight`` alone it is a training-only
auxiliary head of the module, which the exported planner does not hold; with ``model.route_input`` it is the
planner's own, its route read beside the ego status, and the checkpoint keeps it.

Dimensions: B batch, Ns scene queries, D width, P route points.
"""

from __future__ import annotations

from torch import Tensor, nn

from dynflowdrive.model.trajectory_decoder import NUM_COMMANDS


class RouteHead(nn.Module):
    """(scene queries, command) -> (P, 2) route points."""

    def __init__(self, width: int, route_points: int, hidden: int = 256, scale: float = 10.0) -> None:
        """Args: width: D; route_points: P; hidden: the MLP's width; scale: metres per unit of its output."""
        super().__init__()
        self.route_points, self.scale = route_points, scale
        self.command = nn.Embedding(NUM_COMMANDS, width)
        self.net = nn.Sequential(nn.Linear(width, hidden), nn.ReLU(), nn.Linear(hidden, route_points * 2))

    def forward(self, scene: Tensor, command: Tensor) -> Tensor:
        """Args: scene (B, Ns, D); command (B,) int. Returns: (B, P, 2) metres."""
        pooled = scene.mean(dim=1) + self.command(command)  # (B, D)
        return self.scale * self.net(pooled).view(-1, self.route_points, 2)


def route_l1(predicted: Tensor, route: Tensor) -> Tensor:
    """Mean L1 in metres over the route's points and coordinates. Args: (B, P, 2) both. Returns: scalar."""
    if predicted.shape != route.shape:
        raise ValueError(f"route must be {tuple(predicted.shape)} like the prediction, got {tuple(route.shape)}")
    return (predicted - route).abs().mean()
