subdir('device')
subdir('consolidate')
subdir('import')
subdir('noise')
subdir('model')
subdir('nn')
subdir('vae')

# Everything of rsdd but main(), so unit tests link the same code.
rsdd_lib = static_library('rsdd-core',
  'daemon.c', 'server.c', 'rpc.c', 'notify.c',
  'store/store.c', 'store/checkpoint.c',
  'scene/recorder.c', 'scene/process.c', 'scene/import.c', 'scene/render.c',
  'jobs/jobs.c', 'augment/augment.c',
  'image/image.cpp',
  device_sources, consolidate_sources, import_sources, noise_sources, model_sources, nn_sources, vae_model_sources, vae_sources,
  schema_c,
  include_directories : inc,
  dependencies : [rsd_common_dep, uv_dep, sqlite_dep, opencv_dep, openblas_dep, m_dep, thread_dep, import_deps, usb_dep])
rsdd_dep = declare_dependency(link_with : rsdd_lib, include_directories : inc,
  dependencies : [rsd_common_dep, uv_dep, sqlite_dep, openblas_dep, m_dep, thread_dep, import_deps, usb_dep])

rsdd = executable('rsdd', 'main.c',
  dependencies : [rsdd_dep, usb_dep],
  install : true,
  install_dir : get_option('bindir'))
