"""The MLS modes a rig may name: one tuple, imported by the solvers (:mod:`.mls`) and the
rig format (:mod:`.rig_format`), so that neither depends on the other."""

MLS_MODES = ("rigid", "similarity", "affine")
