# The vanilla rule: the score head is supervised by the L2-closest mode.
criterion: none
