device_sources = files('camera.c', 'sim.c', 'sim_scene.c')
