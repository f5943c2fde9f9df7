"""Viability kernels: which (cell, heading[, steering]) states of a track a car at constant
speed can keep safe forever - or, a racing kernel, which (cell, heading, steering, speed
level) states some choice of steering and speed can - built offline in seconds and looked
up on the car."""

from kernels.build import build_kernel
from kernels.file import FORMAT_VERSION, load_kernel, save_kernel
from kernels.kernel import Kernel, MapInfo, contains, state_index
from kernels.params import KernelParams

__all__ = ["FORMAT_VERSION", "Kernel", "KernelParams", "MapInfo", "build_kernel", "contains", "load_kernel",
           "save_kernel", "state_index"]
