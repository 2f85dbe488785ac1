"""The world models a config names (paper eqs. 4-9, docs/design.md "World model"): none, static or flow."""

from __future__ import annotations

from dynflowdrive.config import WORLD_MODEL_KINDS, Config, WorldModelConfig
from dynflowdrive.geometry.cameras import camera_count, make_rig
from dynflowdrive.model.ego_warp import EgoMotionWarp
from dynflowdrive.model.flow_world_model import FlowWorldModel
from dynflowdrive.model.static_world_model import StaticWorldModel
from dynflowdrive.model.world_features import world_latent_tokens


def build_world_model(config: WorldModelConfig, latent_width: int, num_tokens: int, num_future: int,
                      warp: EgoMotionWarp | None = None,
                      delta: int = 1) -> FlowWorldModel | StaticWorldModel | None:
    """The latent world model of ``config.kind``: None for the vanilla planner.

    Args:
        config: the world_model section.
        latent_width: D of z_w (the planner's width).
        num_tokens: Ns tokens of z_w (the planner's scene queries).
        num_future: T waypoints.
        warp: the flow's ego-motion warp of the latent grid (``ego_warp``), else None.
        delta: waypoints between t and the target frame (``data.delta``); the warp reads the pose there.
    """
    if config.kind == "none":
        return None
    if config.kind == "static":
        return StaticWorldModel(config, latent_width, num_tokens, num_future)
    if config.kind == "flow":
        return FlowWorldModel(config, latent_width, num_tokens, num_future, warp, delta)
    raise ValueError(f"world_model.kind must be one of {', '.join(map(repr, WORLD_MODEL_KINDS))}, "
                     f"got {config.kind!r}")


def world_model_of(config: Config) -> FlowWorldModel | StaticWorldModel | None:
    """The world model of a run's config: z_w is D = model.width wide, with the planner's scene queries as
    tokens, or the latent grid's cells of every camera (``world_model.features: grid``); ``ego_warp`` traces the
    world section's camera rig."""
    world = config.world
    tokens = world_latent_tokens(config.world_model, config.model.scene_queries, camera_count(world))
    warp = None
    if config.world_model.ego_warp:
        rig = make_rig(world.cameras, world.image_height, world.image_width, world.num_cameras)
        learned = config.world_model.warp_depth == "learned"
        warp = EgoMotionWarp(rig, config.world_model.warp_subpoints, config.model.width if learned else 0)
    return build_world_model(config.world_model, config.model.width, tokens, config.data.num_future, warp,
                             config.data.delta)
