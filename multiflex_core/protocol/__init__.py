"""The one home of wire formats: message schemas (:mod:`.messages`), Zenoh key
expressions (:mod:`.keys`) and the controller datagram layout (:mod:`.datagram`).
No literal key string or byte layout exists anywhere else in multiflex."""
