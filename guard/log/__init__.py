"""The flight record: step and event records (records), the MCAP writer (writer) and readers
(reader), the hash chain (chain), the recorder the process writes to (recorder), a flight as its logs
hold it (flight), replay (replay) and audit (audit)."""
