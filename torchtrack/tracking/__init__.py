"""Region-based multi-view tracking: modalities, batched Levenberg-Marquardt solver, per-frame tracker."""
