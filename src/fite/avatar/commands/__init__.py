"""The stage-2 commands (``fite train|animate|fit|evaluate``): each module parses its arguments and calls
:mod:`fite.avatar.run` or :mod:`fite.avatar.evaluate`."""
