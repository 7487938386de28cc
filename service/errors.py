"""Domain errors.  Raised by the domain code (which never imports grpc); the server's
interceptor maps each class to one gRPC status code, in one place."""

from __future__ import annotations


class RefinerError(Exception):
    """Base class of every error the service reports to a client."""


class InvalidArgument(RefinerError):
    """A request field is malformed; ``field`` names it (e.g. ``initial_pose.translation``)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


class NotFound(RefinerError):
    """An object id that the catalog does not hold."""


class Overloaded(RefinerError):
    """The bounded admission queue is full: the request was refused before any work."""


class DeadlineExceeded(RefinerError):
    """The client's deadline passed; work stopped at the next step boundary."""


class Cancelled(RefinerError):
    """The client went away; work stopped at the next step boundary."""


class ShuttingDown(RefinerError):
    """The server is draining and admits no new work."""


class ModelError(RefinerError):
    """A model folder or object mesh is missing, corrupt or fails verification."""
