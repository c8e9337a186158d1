"""Edge agent: one agent per edge, local rule and temporal memory. Needs no numpy or scipy."""
