systemd_dep = dependency('systemd', required : false)

unitdir = get_option('systemdsystemunitdir')
if unitdir == '' and systemd_dep.found()
  unitdir = systemd_dep.get_variable(pkgconfig : 'systemdsystemunitdir',
    pkgconfig_define : ['rootprefix', get_option('prefix')], default_value : '')
endif
if unitdir == ''
  unitdir = get_option('prefix') / 'lib/systemd/system'
endif
sysusersdir = get_option('sysusersdir')
if sysusersdir == '' and systemd_dep.found()
  sysusersdir = systemd_dep.get_variable(pkgconfig : 'sysusersdir',
    pkgconfig_define : ['prefix', get_option('prefix')], default_value : '')
endif
if sysusersdir == ''
  sysusersdir = get_option('prefix') / 'lib/sysusers.d'
endif
tmpfilesdir = get_option('tmpfilesdir')
if tmpfilesdir == '' and systemd_dep.found()
  tmpfilesdir = systemd_dep.get_variable(pkgconfig : 'tmpfilesdir',
    pkgconfig_define : ['prefix', get_option('prefix')], default_value : '')
endif
if tmpfilesdir == ''
  tmpfilesdir = get_option('prefix') / 'lib/tmpfiles.d'
endif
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
