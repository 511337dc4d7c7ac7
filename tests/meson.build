test_env = environment()
test_env.set('RSD_BUILD_DIR', meson.project_build_root())
test_env.set('RSD_SOURCE_DIR', meson.project_source_root())
test_env.set('ASAN_OPTIONS', 'halt_on_error=1:abort_on_error=1:print_stacktrace=1:detect_leaks=1')
test_env.set('UBSAN_OPTIONS', 'halt_on_error=1:print_stacktrace=1')
# Tests that only repeat code paths other tests already run under the sanitizers skip
# themselves there, to keep the suite's time (see tests/integration/test_hidden_effects.py).
test_env.set('RSD_SANITIZED', get_option('b_sanitize') == 'none' ? '0' : '1')

subdir('usbemu')
subdir('unit')
subdir('integration')
subdir('systemd')
