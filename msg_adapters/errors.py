"""The one error type every adapter raises on malformed input."""


class MessageFormatError(ValueError):
    """A ROS message cannot be converted: the message names the field and the values seen.

    Subclasses ValueError so callers that treat bad data generically still catch it.
    """

    def __init__(self, field: str, problem: str):
        self.field = field
        self.problem = problem
        super().__init__(f'{field}: {problem}')
