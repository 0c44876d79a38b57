"""The add-on's constants and its one state object (the module-global state of a
Blender session: live bindings, update statistics, the training run)."""

REST_ATTRIBUTE = "neuralmls_rest"  # float vector point attribute: the rest positions
CP_PROP = "neuralmls_cp"  # custom property on an empty: the control point it drives
MATRIX_PROP = "neuralmls_rig_from_local"  # on a stage's mesh: 16 floats, local -> rig space
MODES = (("rigid", "Rigid", "Rotation + translation per point (the rig's default)"),
         ("similarity", "Similarity", "Rotation, uniform scale and translation per point"),
         ("affine", "Affine", "A general linear map per point"))
TRAIN_POLL_S = 0.25  # timer interval while a training runs


class AddonState:
    """Everything the add-on keeps between calls, in one place.

    bindings : holder session_uid -> live.Bound (rebuilt from the objects' settings on demand)
    updates, last_update_s : how many deformations were written, and the last one's time
    busy : True while the handlers update (no re-entry from their own depsgraph updates)
    train_job : the one training run (train_job.TrainJob) or None; train_objects : the
        names of the meshes to bind its rig to; train_scratch : its scratch folder or None;
        train_last : the last message shown in the panel
    """

    def __init__(self):
        self.bindings = {}
        self.updates = 0
        self.last_update_s = 0.0
        self.busy = False
        self.train_job = None
        self.train_objects = ()
        self.train_scratch = None
        self.train_last = ""

    def clear(self):
        """Forget the live bindings (the add-on is being disabled)."""
        self.bindings.clear()


STATE = AddonState()
