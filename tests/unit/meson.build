unit_tests = {
  'framing' : ['test_framing.c'],
  'message' : ['test_message.c'],
  'rpc' : ['test_rpc.c'],
  'store' : ['test_store.c'],
  'sim' : ['test_sim.c'],
  'consolidate' : ['test_consolidate.c'],
  'noise_effects' : ['test_noise_effects.c'],
  'noise_features' : ['test_noise_features.c'],
  'noise_fit' : ['test_noise_fit.c'],
  'noise_compare' : ['test_noise_compare.c'],
  'noise_diagnose' : ['test_noise_diagnose.c'],
  'nn' : ['test_nn.c'],
  'vae' : ['test_vae.c'],
  'vae_gen' : ['test_vae_gen.c'],
}
foreach name, srcs : unit_tests
  exe = executable('test_' + name, srcs,
    dependencies : [rsdd_dep],
    include_directories : inc)
  test(name, exe, suite : 'unit', env : test_env, timeout : 120)
endforeach

# The real D435 recording (librealsense's sample, Apache-2.0, tests/data/realsense/).
realsense_bag = meson.project_source_root() / 'tests' / 'data' / 'realsense' / 'single_depth_color_640x480.bag'
test('rosbag', executable('test_rosbag', 'test_rosbag.c', dependencies : [rsdd_dep], include_directories : inc),
  args : [realsense_bag], suite : 'unit', env : test_env, timeout : 300)
test('npy', executable('test_npy', 'test_npy.c', dependencies : [rsdd_dep], include_directories : inc),
  args : [python.full_path()], suite : 'unit', env : test_env, timeout : 120)

bench_consolidate = executable('bench_consolidate', '../bench/bench_consolidate.c',
  dependencies : [rsdd_dep], include_directories : inc)

# The C VAE against the PyTorch reference (scripts/make-vae-fixtures, tests/data/vae/), and its benchmark.
test('vae_torch', executable('test_vae_torch', 'test_vae_torch.c', dependencies : [rsdd_dep], include_directories : inc),
  args : [meson.project_source_root() / 'tests' / 'data' / 'vae', python.full_path()], suite : 'unit', env : test_env, timeout : 300)
bench_vae = executable('bench_vae', '../bench/bench_vae.c', dependencies : [rsdd_dep], include_directories : inc)

# The HTML report writer (client/report.c, built in here); its sample maps use the daemon's
# colour map and PNG encoder. With an argument it writes the sample page, which
# tests/integration/test_report_render.py renders.
test_report_exe = executable('test_report', 'test_report.c', '../../client/report.c',
  dependencies : [rsdd_dep], include_directories : inc)
test('report', test_report_exe, suite : 'unit', env : test_env, timeout : 120)
