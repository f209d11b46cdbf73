"""Networks of the BiLoc comparison: student backbones (ReActNet-ViT, BinaryViT, BHViT), teacher, decoder."""
