apiVersion: v2
name: kiln
description: >-
  Kiln, photos to a real-time renderable 3D scene: the REST API with its job dispatcher, a
  KubeRay RayCluster for the reconstruction stages, and optionally a bundled PostgreSQL and
  MinIO.
type: application
version: 0.1.0
appVersion: "0.1.0"
kubeVersion: ">=1.29.0-0"
keywords: [3d-reconstruction, ray, kuberay, nerf]
