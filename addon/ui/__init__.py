"""The user interface: properties, panels and the viewport legend. Imports ``core``, ``scene`` and
``render``."""
