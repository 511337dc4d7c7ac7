# Readers of users' existing recordings: ROS bag 2.0 (RealSense Viewer .bag) and NumPy .npy.
# Debian: apt-get install liblz4-dev libbz2-dev (libbz2 has no pkg-config file).
lz4_dep = dependency('liblz4')
bz2_dep = cc.find_library('bz2', has_headers : ['bzlib.h'])

import_sources = files('rosbag.c', 'realsense_bag.c', 'npy.c')
import_deps = [lz4_dep, bz2_dep]
