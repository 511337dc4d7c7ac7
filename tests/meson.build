test_env = environment()
test_env.set('RSD_BUILD_DIR', meson.project_build_root())
test_env.set('RSD_SOURCE_DIR', meson.project_source_root())
test_env.set('ASAN_OPTIONS', 'halt_on_error=1:abort_on_error=1:print_stacktrace=1:detect_leaks=1')
test_env.set('UBSAN_OPTIONS', 'halt_on_error=1:print_stacktrace=1')

subdir('unit')
subdir('integration')
subdir('systemd')
