"""The guard process: its typed configuration (config), the loop that wires the ports (process) and
the command line (cli)."""
