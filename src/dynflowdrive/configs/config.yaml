# The composition every command starts from. Each entry names one file of a group in this folder; a command line
# picks another with GROUP=NAME (for example `scale=trunk_mlp experiment=dynflowdrive`) and sets single values
# with section.key=value. What a file does not set keeps the default of src/dynflowdrive/config.py, the schema
# the composed result is validated against. Later entries override earlier ones: the experiment last.
defaults:
  - world: synthetic
  - world_model: none
  - selection: none
  - setting: ego
  - scale: null
  - experiment: null
  - _self_
