"""Feature maps Φ (torch for meta-training, numpy for run time), objectives, trainer, checkpoints."""
