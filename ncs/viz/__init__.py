"""Looking at runs: Rerun (offline and live) and static figures.

``style``    entity paths, colours and markers shared by both Rerun loggers
``rerun``    a recording into Rerun, with its blueprint (``ncs view``)
``summary``  the run in one table, for the overview tab
``live``     a run into Rerun while it goes on (fed by the recorder, ``ncs run --rerun``)
``render``   every tab of the view to PNG with a headless viewer (``ncs view --png``)
``viewer``   starting a viewer on this display, on loopback only
``figures``  paper-style matplotlib figures (``ncs plot``)
"""
