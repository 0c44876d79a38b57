"""The NeuralMLS panel in the 3D view's sidebar."""

import bpy

from .live import active_holder, active_mesh, members
from .operators import (NEURALMLS_OT_apply, NEURALMLS_OT_bind, NEURALMLS_OT_load,
                        NEURALMLS_OT_reset, NEURALMLS_OT_save)
from .state import STATE
from .training import draw_training


class NEURALMLS_PT_panel(bpy.types.Panel):
    bl_label = "NeuralMLS"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "NeuralMLS"

    def draw(self, context):
        layout = self.layout
        mesh = active_mesh(context)
        holder = active_holder(context)
        if mesh is None and holder is None:
            layout.label(text="Select a mesh (or one of its control empties)")
            return
        if mesh is not None:
            layout.operator(NEURALMLS_OT_bind.bl_idname,
                            text="Rebind Rig…" if holder is not None else "Bind Rig…",
                            icon="EMPTY_AXIS")
        if holder is not None:
            s = holder.neuralmls
            layout.label(text=bpy.path.basename(s.rig_path), icon="FILE")
            if holder.type == "EMPTY":
                layout.label(text=f"stage rig: {len(members(holder))} mesh(es)")
            layout.prop(s, "live")
            layout.prop(s, "temperature")
            layout.prop(s, "mode")
            row = layout.row(align=True)
            row.operator(NEURALMLS_OT_reset.bl_idname, icon="LOOP_BACK")
            row.operator(NEURALMLS_OT_apply.bl_idname, icon="SHAPEKEY_DATA")
            row = layout.row(align=True)
            row.operator(NEURALMLS_OT_save.bl_idname, text="Save", icon="EXPORT")
            row.operator(NEURALMLS_OT_save.bl_idname, text="Save Keyed",
                         icon="KEYFRAME").keyed = True
            row.operator(NEURALMLS_OT_load.bl_idname, text="Load", icon="IMPORT")
            if s.engine_note:
                layout.label(text=f"Weights: {s.engine_note.split(' (')[0]}")
            if STATE.updates:
                layout.label(text=f"Last update: {STATE.last_update_s * 1e3:.0f} ms")
        draw_training(layout, context, mesh)
