"""Training loops (``partpose train``)."""
