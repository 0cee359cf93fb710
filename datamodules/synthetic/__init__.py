"""The Lightning datamodules of the procedural world (`dran_lightning.world`): two-view pairs and
retrieval tuples rendered on the fly."""
