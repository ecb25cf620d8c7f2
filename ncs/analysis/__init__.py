"""Reading runs back and saying what they did.

``columns``  a run's messages as numpy columns (the one in-memory form)
``run``      the one reader: an MCAP file into columns
``counts``   solves, infeasible solves, underruns: counted in one place
``contraction`` the bound of Algorithms 1 and 2 checked at each block end
``report``   the ``ncs inspect`` report (JSON, with its stable keys)
``text``     the report as text
``table``    the per-tick CSV of ``simulate --csv`` and ``export``
"""
