# Noise models in the daemon: scenes as datasets, the model tables, the fit/compare/diagnose jobs.
model_sources = files('dataset.c', 'model_store.c', 'scores.c', 'model_jobs.c', 'model_rpc.c')
