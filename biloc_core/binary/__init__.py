"""Binary building blocks: quantizers (Eqs. 1-2 of BiLoc, RSign, RPReLU, attention-matrix quantizers), binary
layers (BinaryLinear, BinaryConv2d, BinaryMatmul, patch merging) and binary attention / transformer layers."""
