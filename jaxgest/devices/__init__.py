"""Where the computation runs: CPU process and compiler settings (``cpu``), the process group (``distributed``),
device placement over a mesh (``mesh``), and whether a step fits the host's memory (``memory``)."""
