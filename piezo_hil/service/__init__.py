"""The service: everything that talks Zenoh (daemon and its sink, the remote plant and its block protocol, access control, sessions, the client)."""
