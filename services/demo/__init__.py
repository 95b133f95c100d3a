"""`skyfuse demo`: the whole mission in one command, and its report (issue 13)."""
