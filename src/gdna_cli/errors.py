"""User-facing errors: the CLI prints their message on one line and exits with code 2."""


class GdnaError(Exception):
    """A problem with the user's input (file, flag, value); never a bug in gdna-cli."""


class PoseFormatError(GdnaError):
    """A pose file (.npz) or motion file (.bvh) that cannot be used."""


class BetasError(GdnaError):
    """Body-shape parameters of the wrong shape or outside [0, 1]."""


class TrainingStopped(Exception):
    """A training run stopped on request (Ctrl-C or SIGTERM) after a step, its checkpoint written: exit code 130.

    Not a user error: the run resumes from that checkpoint with ``--resume``, bit-exactly.
    """

    def __init__(self, step: int, total: int, checkpoint):
        super().__init__(f"stopped at step {step} of {total}; checkpoint {checkpoint} written, "
                         f"continue with the same command and --resume")
        self.step, self.total, self.checkpoint = step, total, checkpoint
