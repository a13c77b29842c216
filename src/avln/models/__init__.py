"""Visual backbones with the parameter names of timm / torchvision, so their checkpoints load as is."""
