"""The add-on's properties: each object's settings and the add-on's preferences."""

import bpy
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty,
                       StringProperty)

from .live import settings_changed
from .state import MODES


class NeuralMLSObjectSettings(bpy.types.PropertyGroup):
    rig_path: StringProperty(name="Rig", subtype="FILE_PATH",
                             description="A .rig written by 'neuralmls train'")
    bound: BoolProperty(name="Bound", default=False)
    holder: PointerProperty(name="Rig object", type=bpy.types.Object,
                            description="The rig Empty of the stage this mesh is bound with")
    temperature: FloatProperty(name="Temperature", default=1.0, min=1e-3, soft_max=10.0,
                               precision=3, update=settings_changed,
                               description="Softmax temperature: low = interpolating, "
                                           "high = smooth")
    mode: EnumProperty(name="Mode", items=MODES, default="rigid", update=settings_changed)
    live: BoolProperty(name="Live", default=True, update=settings_changed,
                       description="Deform the mesh whenever an empty moves or the frame changes")
    engine_note: StringProperty(name="Engine", default="")
    train_control_points: StringProperty(
        name="Control Points", subtype="FILE_PATH",
        description="The control-point JSON to train with (positions in the mesh's coordinates)")
    train_asset: StringProperty(
        name="Asset", subtype="FILE_PATH",
        description="The file to train on (OBJ/PLY/USD); empty: this mesh, exported as it is "
                    "at rest")
    train_output: StringProperty(name="Rig Output", subtype="FILE_PATH",
                                 description="Where the trained rig goes (empty: next to the "
                                             ".blend, or in the temporary folder)")
    train_steps: IntProperty(name="Steps", default=0, min=0,
                             description="Training steps (0: the trainer's default)")


class NeuralMLSPreferences(bpy.types.AddonPreferences):
    bl_idname = __package__

    executable: StringProperty(
        name="neuralmls executable", subtype="FILE_PATH",
        description="The 'neuralmls' command of an environment with the training extra "
                    "(torch), e.g. /path/to/.venv/bin/neuralmls")

    def draw(self, context):
        self.layout.prop(self, "executable")


def preferences(context=None):
    addon = (context or bpy.context).preferences.addons.get(__package__)
    return addon.preferences if addon is not None else None
