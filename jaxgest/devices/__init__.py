"""Where the computation runs: CPU process and compiler settings (``cpu``), the process group (``distributed``),
and device placement over a mesh (``mesh``)."""
