# The consolidation library: pure functions on plain buffers (OpenCV calls live in
# daemon/image/image.cpp). Paths are relative to this directory.
consolidate_sources = files('consolidate.c', 'median.c', 'cbf.c')
