"""Camera tracking: one interface, several backends (``gt`` stub, ``orbslam3``)."""
