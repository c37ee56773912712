"""The modes of the sequential localizer as one table of what each one does.

=========  ========  =====  ====  =====
mode       odometry  fixes  fuse  batch
=========  ========  =====  ====  =====
odometry   yes       no     yes   no
single     no        yes    no    no
online     yes       yes    yes   no
offline    yes       yes    yes   yes
=========  ========  =====  ====  =====

* ``odometry``: KISS-ICP only, dead reckoning from frame 0's prior;
* ``single``: SIBCL on every frame from the paper's sampled prior (+-10 m, +-30 deg around the
  truth, seeded per frame), no fusion: the single-frame baseline on a sequence;
* ``online``: closed loop with iSAM2: frame k's refinement starts from the fused estimate of
  frame k-1 composed with the odometry step k-1 -> k; every estimate uses only the past;
* ``offline`` (default): the same closed-loop pass, then batch smoothing of the whole graph.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Mode:
    """What one mode of ``sibcl-fg smooth`` does."""

    name: str
    odometry: bool  # KISS-ICP steps between frames
    fixes: bool  # a SIBCL fix per frame: the model, the satellite tiles, decoded images
    fuse: bool  # the iSAM2 closed loop; without it every frame starts from its sampled prior
    batch: bool  # batch smoothing after the online pass (whose estimates are reported too)

    @property
    def image_check(self) -> str:
        """How the drive's images are checked on loading (``KittiSequence.verify_images``):
        the fixes decode each one, so that a corrupt image skips its frame like a corrupt
        scan instead of failing the drive when the fix needs it."""
        return "decode" if self.fixes else "header"


MODES: dict[str, Mode] = {
    m.name: m
    for m in (
        Mode("odometry", odometry=True, fixes=False, fuse=True, batch=False),
        Mode("single", odometry=False, fixes=True, fuse=False, batch=False),
        Mode("online", odometry=True, fixes=True, fuse=True, batch=False),
        Mode("offline", odometry=True, fixes=True, fuse=True, batch=True),
    )
}
"""The modes by name, in the order of the module docstring."""

__all__ = ["MODES", "Mode"]
