"""The adaptive mechanisms. Each works on view indices, images or tensors only: no agents, no worlds."""
