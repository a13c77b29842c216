"""avln: input-adaptive inference for vision-and-language navigation agents."""

__version__ = "0.1.0"
