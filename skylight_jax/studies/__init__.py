"""Studies over many experiments: sensitivity batches, the trade study, sweeps."""
