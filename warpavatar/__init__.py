"""warpavatar: head avatars with hand contacts from a monocular video.

Warp kernels (``warpavatar.kernels``) carry geometry and physics, simulators live in
``warpavatar.sims``, and torch carries the networks. Importing this package is cheap: Warp is
initialised lazily by :func:`warpavatar.interop.init_warp` on the first op call.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
