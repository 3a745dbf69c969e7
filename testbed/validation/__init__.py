"""Physics validation of the Joule risk: open-loop sweeps, model fits, closed-loop checks."""
