//! COCO run-length encoding of binary masks, byte-identical to pycocotools.
