# The noise-effect library: pure C on plain buffers (no libuv/SQLite). Paths are relative to
# this directory.
noise_sources = files('effects.c', 'model.c', 'features.c', 'stats.c', 'fit.c', 'compare.c',
  'diagnose.c', 'excess.c')
