"""Everything about a run's MCAP log: writing it (``record``, the recorder process), reading it
(``reader``), and what is made from it: ``replay``, ``summary``, ``report`` (figures) and
``foxglove`` (export and live view)."""
