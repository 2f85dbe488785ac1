"""Data sources and the contract they share: the Sample (``sample``), the loader, ``open_split``."""
