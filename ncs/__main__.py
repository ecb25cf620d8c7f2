"""``python -m ncs``: the ``ncs`` console script (:mod:`ncs.entry`)."""

from ncs.entry import entry

entry()
