systemd_dep = dependency('systemd', required : false)

# Each directory: the option if set, else systemd.pc's variable, else a fallback under prefix.
dirs = {}
foreach d : [['systemdsystemunitdir', 'rootprefix', 'lib/systemd/system'],
             ['sysusersdir', 'prefix', 'lib/sysusers.d'],
             ['tmpfilesdir', 'prefix', 'lib/tmpfiles.d']]
  v = get_option(d[0])
  if v == '' and systemd_dep.found()
    v = systemd_dep.get_variable(pkgconfig : d[0], pkgconfig_define : [d[1], get_option('prefix')],
      default_value : '')
  endif
  dirs += {d[0] : v != '' ? v : get_option('prefix') / d[2]}
endforeach
unitdir = dirs['systemdsystemunitdir']
sysusersdir = dirs['sysusersdir']
tmpfilesdir = dirs['tmpfilesdir']
udevrulesdir = get_option('udevrulesdir')
if udevrulesdir == ''
  udevrulesdir = get_option('prefix') / 'lib/udev/rules.d'   # there is no udev.pc
endif

unit_conf = configuration_data()
unit_conf.set('bindir', get_option('prefix') / get_option('bindir'))
unit_conf.set('docdir', get_option('prefix') / get_option('datadir') / 'doc/rsd')
rsdd_service = configure_file(input : 'rsdd.service.in', output : 'rsdd.service',
  configuration : unit_conf)
install_data(rsdd_service, 'rsdd.socket', install_dir : unitdir)
install_data('rsd.sysusers', rename : 'rsd.conf', install_dir : sysusersdir)
install_data('rsd.tmpfiles', rename : 'rsd.conf', install_dir : tmpfilesdir)
install_data('60-rsd.rules', install_dir : udevrulesdir)
