"""What goes between mocapd and its clients: every message (:mod:`.messages`, docs/protocol.md) and the control
token (:mod:`.token_file`)."""
