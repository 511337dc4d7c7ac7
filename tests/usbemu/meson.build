# The emulated D435 (tests/usbemu/README.md): a pure-C model of the camera's USB side, and
# (with umockdev) rsd-usbemu, which serves it to real processes through umockdev's preload.
usbemu_model_lib = static_library('rsd-usbemu-model', 'd435_model.c', 'emu_control.c',
  include_directories : inc,
  dependencies : [m_dep])
usbemu_model_dep = declare_dependency(link_with : usbemu_model_lib,
  include_directories : [inc, include_directories('.')],
  dependencies : [m_dep])

test('usbemu_model', executable('test_d435_model', 'test_d435_model.c',
    dependencies : [usbemu_model_dep]),
  suite : 'unit', env : test_env, timeout : 60)

# rsd-usbemu, the umockdev harness (only with umockdev; the build does not need it).
umockdev_dep = dependency('umockdev-1.0', required : false)
usbemu_glib_dep = dependency('glib-2.0', required : false)
usbemu_gio_dep = dependency('gio-unix-2.0', required : false)
if umockdev_dep.found() and usbemu_glib_dep.found() and usbemu_gio_dep.found()
  # The harness links the preload too, as libusb's tests/umockdev.c does: its own uevents
  # (umockdev_testbed_uevent) are only delivered from inside the mock environment.
  # (one -Wl argument: meson moves a separate -l out of the push/pop-state bracket)
  umockdev_preload_dep = declare_dependency(
    link_args : ['-Wl,--push-state,--no-as-needed,-lumockdev-preload,--pop-state'])
  rsd_usbemu = executable('rsd-usbemu', 'rsd-usbemu.c',
    dependencies : [usbemu_model_dep, umockdev_dep, usbemu_glib_dep, usbemu_gio_dep,
                    umockdev_preload_dep])
  # Plain libusb in a preloaded child process of the harness.
  test_usbemu_libusb = executable('test_usbemu_libusb', 'test_usbemu_libusb.c',
    dependencies : [usb_dep, usbemu_model_dep])
  test('usbemu_libusb', rsd_usbemu,
    args : ['--control', meson.current_build_dir() / 'usbemu_libusb.sock', '--',
            test_usbemu_libusb.full_path()],
    depends : [test_usbemu_libusb],
    suite : 'unit', env : test_env, timeout : 120, is_parallel : false)
else
  rsd_usbemu = disabler()
endif
