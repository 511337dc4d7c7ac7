# The conditional VAE: the model on daemon/nn (vae.c, its files vae_io.c), its data, the
# training job, generation.
vae_model_sources = files('vae.c', 'vae_io.c')
vae_sources = files('vae_data.c', 'vae_gen.c', 'vae_train.c', 'vae_rpc.c')
