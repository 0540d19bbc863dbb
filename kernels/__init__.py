"""skyscene's inference: reversible-jump moves, the NumPyro kernel, slice sampling, SMC, diagnostics."""
