"""The deployment's trust: the key directory (keys) and the zenoh TLS and access-control
settings built from it (zenoh_tls)."""
