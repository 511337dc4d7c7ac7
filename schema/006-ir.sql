-- rsd schema, migration 6: the left infrared image (8-bit, registered to depth) of each
-- frame, and its per-pixel median over the frames a consolidation kept. NULL where the
-- source gave no IR (the USB driver for now, imported scenes, scenes recorded before this).
ALTER TABLE frames ADD COLUMN ir_png BLOB;              -- PNG, Y8
ALTER TABLE scene_gt ADD COLUMN ir_median BLOB;         -- PNG, Y8
