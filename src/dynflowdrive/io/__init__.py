"""The I/O floor: files written whole (``files``) and the outputs a command may replace (``outputs``).

Nothing here imports the package above ``dynflowdrive.errors``; every other layer may import it.
"""
