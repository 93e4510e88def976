"""Annotate real sequences of the user's parts with a ChArUco board (see docs/annotate.md)."""
