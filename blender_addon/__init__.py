"""NeuralMLS for Blender: pose a trained rig live and hand the pose back to the pipeline.

Bind a ``.rig`` to the active mesh (one Empty per control point, parented to the mesh),
or a rig trained on a USD stage to the stage's imported meshes (the empties under one
rig Empty; each mesh deformed in world space through its own transform). Move or animate
the empties and the meshes follow (learned weights computed once at bind, rigid /
similarity / affine MLS per update). Save deformation writes the project's control-point
JSON (targets by name, in the rig's space), so ``neuralmls deform`` reproduces the pose;
Load deformation poses the empties from such a file; Apply bakes the pose as a shape key.
Train runs the configured ``neuralmls train`` in a subprocess and binds its result.

Modules: ``state`` (constants and the one state object), ``live`` (the live binding and
its handlers), ``properties``, ``operators``, ``training`` and ``panel``; ``binding`` and
``train_job`` are the bpy-free core.
"""

import bpy
from bpy.props import PointerProperty

from .live import HANDLERS
from .operators import (NEURALMLS_OT_apply, NEURALMLS_OT_bind, NEURALMLS_OT_load,
                        NEURALMLS_OT_reset, NEURALMLS_OT_save)
from .panel import NEURALMLS_PT_panel
from .properties import NeuralMLSObjectSettings, NeuralMLSPreferences
from .state import STATE
from .training import NEURALMLS_OT_train, NEURALMLS_OT_train_cancel, train_tick

CLASSES = (NeuralMLSObjectSettings, NeuralMLSPreferences, NEURALMLS_OT_bind, NEURALMLS_OT_reset,
           NEURALMLS_OT_save, NEURALMLS_OT_load, NEURALMLS_OT_apply, NEURALMLS_OT_train,
           NEURALMLS_OT_train_cancel, NEURALMLS_PT_panel)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Object.neuralmls = PointerProperty(type=NeuralMLSObjectSettings)
    for handlers, fn in HANDLERS:
        if fn not in handlers:
            handlers.append(fn)


def unregister():
    if STATE.train_job is not None:
        STATE.train_job.cancel()
        train_tick()
    if bpy.app.timers.is_registered(train_tick):
        bpy.app.timers.unregister(train_tick)
    for handlers, fn in HANDLERS:
        while fn in handlers:
            handlers.remove(fn)
    STATE.clear()
    del bpy.types.Object.neuralmls
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)


__all__ = ["CLASSES", "STATE", "register", "train_tick", "unregister"]
