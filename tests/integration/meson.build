# Integration tests: real rsdd and rsdctl processes, real sockets, a real SQLite file.
# Each test_*.py is a standalone unittest program (exit 77 = skipped).
integration_tests = [
  ['test_record_export', 150],
  ['test_bad_requests', 120],
  ['test_crash_recovery', 120],
  ['test_shutdown', 120],
  ['test_unplug', 120],
  ['test_events', 150],
  ['test_disturbance', 120],
  ['test_protocol_doc', 120],
  ['test_socket_activation', 120],
  ['test_rsdctl', 120],
  ['test_rsdctl_jobs', 150],
  ['test_storage_full', 120],
  ['test_watchdog', 120],
  ['test_consolidation', 240],
  ['test_ir', 180],
  ['test_noise_model', 400],
  ['test_model_improve', 180],
  ['test_vae_train', 400],
  ['test_augment', 240],
  ['test_downstream', 600],
  ['test_usb_camera', 300],
]

# tests/meson.build's test_env sets RSD_BUILD_DIR, RSD_SOURCE_DIR and the sanitizer options.
if is_variable('test_env')
  integration_env = test_env
else
  integration_env = environment({
    'RSD_BUILD_DIR' : meson.project_build_root(),
    'RSD_SOURCE_DIR' : meson.project_source_root(),
  })
endif

foreach t : integration_tests
  test(t[0], python,
    args : [files(t[0] + '.py')],
    suite : 'integration',
    is_parallel : false,
    timeout : t[1],
    env : integration_env,
    depends : [rsdd, rsdctl],
    workdir : meson.current_source_dir())
endforeach

# The report page rendered by headless Chromium (skipped without /usr/bin/chromium).
test('test_report_render', python,
  args : [files('test_report_render.py'), test_report_exe],
  suite : 'integration',
  timeout : 180,
  env : integration_env,
  workdir : meson.current_source_dir())

# Hidden effect, one test per effect the simulator can produce (tests/integration/noiseloop.py
# HIDDEN) plus the control "none", with the library's own truth (hidden_*); and the same loop on
# misspecified truth (alt_hidden_*): the simulator's independent implementations of the hidden
# effects (rsdd --sim-truth alt, daemon/device/sim_truth_alt.h), whose functional forms are not
# the library's. The alt specular dropout (glossy surfaces facing the projector) shows only in
# the IR the simulator records with every frame (its saturation), not in colour. They may run
# side by side: each has its own daemon.
hidden_sweeps = [
  ['library', 'hidden_', ['low_albedo_dropout', 'grazing_dropout', 'specular_dropout', 'textureless_dropout',
                          'range_limit', 'incidence_angle', 'edge_flying_pixels', 'none']],
  ['alt', 'alt_hidden_', ['low_albedo_dropout', 'grazing_dropout', 'textureless_dropout', 'range_limit',
                          'edge_flying_pixels', 'specular_dropout', 'none']],
]
foreach sweep : hidden_sweeps
  foreach effect : sweep[2]
    test(sweep[1] + effect, python,
      args : [files('test_hidden_effects.py'), '--truth', sweep[0], effect],
      suite : 'integration',
      timeout : 400,
      env : integration_env,
      depends : [rsdd, rsdctl],
      workdir : meson.current_source_dir())
  endforeach
endforeach
