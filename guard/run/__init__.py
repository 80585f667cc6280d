"""The guard process: its typed configuration (config), the loop that wires the ports (process), the
command line (cli), and the key and log commands (keys_cmd, log_cmd)."""
