"""The pure decision core: no IO, no clock. Algorithm 1 (supervisor, with its security OP in op), the
opacity checks (opacity), the robust set-up (robust), the dead-man check (deadman), axis layouts
(axes), timing (timing) and the engaged step that ties them (step)."""
