"""User-facing errors: the CLI prints their message on one line and exits with code 2."""


class GdnaError(Exception):
    """A problem with the user's input (file, flag, value); never a bug in gdna-cli."""


class PoseFormatError(GdnaError):
    """A pose file (.npz) or motion file (.bvh) that cannot be used."""


class BetasError(GdnaError):
    """Body-shape parameters of the wrong shape or outside [0, 1]."""
