# The network library: tensors in arenas, layers with forward and backward, Adam, safetensors.
nn_sources = files('nn.c', 'conv.c', 'layers.c', 'safetensors.c')
