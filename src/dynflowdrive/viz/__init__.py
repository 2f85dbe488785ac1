"""Pictures: the BEV and camera drawing helpers (``plotting``), a checkpoint's figures (``figures``) and a
dataset's contact sheet (``inspect``)."""
