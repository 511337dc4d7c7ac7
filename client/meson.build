# rsdctl, the command-line client.
rsdctl = executable('rsdctl',
  'rsdctl.c', 'augment.c', 'scene.c', 'job.c', 'model.c', 'report.c', 'rpc.c', 'table.c', 'progress.c',
  dependencies : [rsd_common_dep, m_dep],
  install : true)

install_data('rsdctl.bash-completion',
  rename : 'rsdctl',
  install_dir : get_option('datadir') / 'bash-completion' / 'completions')
