"""map-build's stages, in the order a frame meets them (:class:`evmap.tools.pipeline.MapBuildPipeline`
runs them):

1. :class:`~.source.FrameSource` (``data``): the sequence opened, the frames used, posed, loaded
   and checked;
2. :class:`~.perceive.PerceiveStage` (``perception``): the network's evidence and the eyes' α
   (the α-Net, the scale choice, the depth's geometry as a second source, the LiDAR sensor);
3. :class:`~.trust.FrameTrust` (``perception``'s trust keys): the frame's α after perception —
   a scan of another sensor than the network's, α over time;
4. :class:`~.fuse.BackProjection` (``mapping``): pixels or points into the world;
5. :class:`~.trust.MapTrustStage` (``alpha_map``): the map checks the frame, after
   back-projection and before fusion, on the map;
6. :class:`~.fuse.FuseStage` (``mapping``): Dempster's rule into the voxel map, and the
   ground-truth counts; with ``--mesh``, :class:`~.mesh.MeshStage` (``mesh``): the same depth
   into a TSDF, and the semantic mesh extracted from it;
7. :class:`~.sinks.Sinks` (``output``, ``rerun``): map.npz and map.ply (mesh.ply and tsdf.npz), config.yaml,
   metrics.json, the rerun recording, checkpoints.

Each stage times itself on the run's :class:`~.clock.StageClock`.
"""
