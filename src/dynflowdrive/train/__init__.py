"""Training: the LightningModule (``module``), the ``train`` loop (``loop``), checkpoints (``checkpoint``).

Import from the submodules: ``dynflowdrive.train.checkpoint`` (load a planner for prediction) does not
import Lightning, ``dynflowdrive.train.loop`` does.
"""
