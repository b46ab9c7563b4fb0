"""Reports: the demo report, benchmark tables and figures."""
