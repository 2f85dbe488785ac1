"""The world models a config names: ``world_model.kind`` -> its class, written out here (docs/extending.md).

``none`` is the vanilla planner, without a world model. Every other name maps to a
:class:`~dynflowdrive.model.world_interface.WorldModel`: the LAW-style static regression (docs/design.md
section 3.5) and the paper's flow (section 3.4, with the live reading's counterfactual futures and warped
cameras as its options). The checks of a config that depend on the world model read what the classes declare
(``gives_stability``, ``warps_ego_motion``), so config.py names no world model.
"""

from __future__ import annotations

from dynflowdrive.config import Config, ConfigError
from dynflowdrive.model.flow_world_model import FlowWorldModel
from dynflowdrive.model.static_world_model import StaticWorldModel
from dynflowdrive.model.world_interface import WorldModel

WORLD_MODELS: dict[str, type[WorldModel] | None] = {
    "none": None,  # the vanilla planner
    "static": StaticWorldModel,
    "flow": FlowWorldModel,
}


def world_model_class(kind: str) -> type[WorldModel] | None:
    """The class ``world_model.kind`` names (None for ``none``).

    Raises:
        ConfigError: ``kind`` is not a key of :data:`WORLD_MODELS`; the message lists them.
    """
    if kind not in WORLD_MODELS:
        raise ConfigError(f"world_model.kind must be one of {', '.join(map(repr, WORLD_MODELS))}, got {kind!r}")
    return WORLD_MODELS[kind]


def kinds_that(capability: str) -> list[str]:
    """The names whose class declares ``capability`` (``gives_stability``, ``gives_flow_loss``,
    ``warps_ego_motion``)."""
    return [kind for kind, world_class in WORLD_MODELS.items() if getattr(world_class, capability, False)]


def check_world_model(config: Config) -> type[WorldModel] | None:
    """The class of ``config.world_model.kind`` (None: the vanilla planner), once the config asks of it only what
    it declares.

    Raises:
        ConfigError: an unknown kind; ``selection.criterion: l2_rec_stability`` with a world model that gives no
            stability; ``world_model.ego_warp`` with one that does not warp.
    """
    world = config.world_model
    world_class = world_model_class(world.kind)
    if config.selection.criterion == "l2_rec_stability" and not getattr(world_class, "gives_stability", False):
        raise ConfigError(f"selection.criterion 'l2_rec_stability' needs world_model.kind "
                          f"{' or '.join(map(repr, kinds_that('gives_stability')))} (a world model that gives the "
                          f"stability S), got {world.kind!r}")
    if world.ego_warp and not getattr(world_class, "warps_ego_motion", False):
        raise ConfigError(f"world_model.ego_warp needs world_model.kind "
                          f"{' or '.join(map(repr, kinds_that('warps_ego_motion')))} (a world model that warps its "
                          f"start to each trajectory's pose), got {world.kind!r}")
    return world_class


def world_model_of(config: Config) -> WorldModel | None:
    """The world model of a run's config (None for ``none``), checked by :func:`check_world_model`."""
    world_class = check_world_model(config)
    return None if world_class is None else world_class.from_config(config)
