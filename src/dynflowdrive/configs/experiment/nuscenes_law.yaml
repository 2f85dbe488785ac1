# @package _global_
# DynFlowDrive on nuScenes, the paper's LAW-based setting (setting/law.yaml), evaluated with the VAD protocol.
defaults:
  - override /world: nuscenes
  - override /setting: law
  - override /world_model: flow
  - override /selection: stability
  - _self_
