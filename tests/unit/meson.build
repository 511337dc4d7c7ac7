unit_tests = {
  'framing' : ['test_framing.c'],
  'message' : ['test_message.c'],
  'rpc' : ['test_rpc.c'],
  'store' : ['test_store.c'],
  'sim' : ['test_sim.c'],
  'sim_alt' : ['test_sim_alt.c'],
  'sim_ir' : ['test_sim_ir.c'],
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
# The USB driver's pure parts on the emulated D435's bytes (tests/usbemu).
foreach name : ['usb_desc', 'usb_payload', 'usb_hwmon']
  test(name, executable('test_' + name, 'test_' + name + '.c',
      dependencies : [rsdd_dep, usbemu_model_dep], include_directories : inc),
    suite : 'unit', env : test_env, timeout : 120)
endforeach
# The USB camera on a real loop over a fault-injecting fake transport.
test('usb_camera_fake', executable('test_usb_camera_fake', 'test_usb_camera_fake.c', 'usb_transport_fake.c',
    dependencies : [rsdd_dep, usbemu_model_dep], include_directories : inc),
  suite : 'unit', env : test_env, timeout : 120)
# The libusb transport and the camera over the real libusb, under the umockdev harness
# (tests/usbemu; rsd_usbemu is a disabler without umockdev, which disables this test).
test_usb_libusb = executable('test_usb_libusb', 'test_usb_libusb.c',
  dependencies : [rsdd_dep, usbemu_model_dep], include_directories : inc)
test('usb_libusb', rsd_usbemu,
  args : ['--control', meson.current_build_dir() / 'usb_libusb.sock', '--', test_usb_libusb.full_path()],
  depends : [test_usb_libusb],
  suite : 'unit', env : test_env, timeout : 120, is_parallel : false)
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
# The USB camera's frame path (payload parsing, assembly, YUY2 to RGB): scripts/bench/usbframe.
bench_usb_frame = executable('bench_usb_frame', '../bench/bench_usb_frame.c', dependencies : [rsdd_dep], include_directories : inc)

# The HTML report writer (client/report.c, built in here); its sample maps use the daemon's
# colour map and PNG encoder. With an argument it writes the sample page, which
# tests/integration/test_report_render.py renders.
test_report_exe = executable('test_report', 'test_report.c', '../../client/report.c',
  dependencies : [rsdd_dep], include_directories : inc)
test('report', test_report_exe, suite : 'unit', env : test_env, timeout : 120)
