"""The error the service raises for what a client got wrong (answered with its HTTP status)."""


class ServiceError(Exception):
    """An error the client caused; status is the HTTP status to answer with."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status, self.message = status, message
