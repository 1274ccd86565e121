"""pointworld.geometry: pure numpy/torch geometry, importing nothing else of ours.

cameras     OpenCV pinhole back-projection / projection, depth-consistency test
se3         rigid transforms, quaternions (wxyz), rotations (numpy and torch)
voxel       one point per occupied voxel
bounds      workspace cube filter over a whole clip
crop        multi-sphere cropping far from the robot, subsampling caps
normals     PCA surface normals oriented toward the camera
neighbors   distance from scene points to the nearest robot point per step
differences mid-point finite differences over time (velocity, acceleration)
"""
