"""The user-facing error type shared by the core, the Blender layer and the command line."""


class PBVRError(ValueError):
    """Something the user can fix: operators report it, the command line prints it and exits 2."""
