device_sources = files('camera.c', 'sim.c', 'sim_scene.c', 'sim_truth_alt.c',
  'usb/d4xx.c', 'usb/uvc_desc.c', 'usb/uvc_probe.c', 'usb/uvc_payload.c', 'usb/yuy2.c', 'usb/hwmon.c',
  'usb/usb_transport_libusb.c', 'usb/usb_camera.c')
