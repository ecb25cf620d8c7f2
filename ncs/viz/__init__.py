"""Looking at runs: Rerun (offline and live) and static figures.

``style``    entity paths, colours and markers shared by both Rerun loggers
``rerun``    a recording into Rerun, with its blueprint (``ncs view``)
``live``     a run into Rerun while it goes on (fed by the recorder, ``ncs run --rerun``)
``figures``  paper-style matplotlib figures (``ncs plot``)
"""
