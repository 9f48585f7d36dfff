"""The one home of wire formats: message schemas (:mod:`.messages`), Zenoh key
expressions (:mod:`.keys`) and the controller datagram layout (:mod:`.datagram`) — and the
planner's clock-free side of the plan / event exchange of a job (:mod:`.job_run`).
No literal key string or byte layout exists anywhere else in multiflex."""
