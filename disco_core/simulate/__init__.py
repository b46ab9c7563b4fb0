"""The virtual DISCO rig: scene files, the ground-truth material field, effects, frame rendering."""
