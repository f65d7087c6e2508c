"""Shape-completion networks: PSSNet (the method's prior) and VAE_GAN (the paper's baseline)."""
