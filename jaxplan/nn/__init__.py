"""Networks: graph attention, scene encoders, the diffusion denoiser, the predictor."""
