# @package _global_
# DynFlowDrive on nuScenes, the paper's SSR-based setting (setting/ssr.yaml), evaluated with the VAD protocol.
defaults:
  - override /world: nuscenes
  - override /setting: ssr
  - override /world_model: flow
  - override /selection: stability
  - _self_
