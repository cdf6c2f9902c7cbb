"""lucy-hil: the project-wide leaf module (version and the root exception).

Every package may import this module; it imports nothing of the project.
"""

__version__ = "0.1.0"
