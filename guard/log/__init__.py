"""The flight record: step and event records (records), the MCAP writer and readers (mcaplog), the
hash chain (chain), the recorder the process writes to (recorder), replay and audit (tools)."""
