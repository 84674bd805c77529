"""Make the two derived test images from fisheye_fau.jpg (run from this folder; kept for the record).

- frame_fau.jpg: the central 4:3 band (1088x816) of the circular fisheye, so the image circle is
  cut by the frame's top and bottom (a fisheye on a 4:3 sensor), reduced to 544x408.
- equirect_fau.jpg: the fisheye reprojected to a 512x256 equirectangular panorama, taking the lens
  as equidistant with a 180-degree field of view looking down; the hemisphere it does not see
  (the upper half) is filled mid-grey.
"""

import cv2
import numpy as np

src = cv2.imread("fisheye_fau.jpg")
h, w = src.shape[:2]
band = src[(h - 816) // 2:(h - 816) // 2 + 816]
cv2.imwrite("frame_fau.jpg", cv2.resize(band, (544, 408), interpolation=cv2.INTER_AREA), [cv2.IMWRITE_JPEG_QUALITY, 90])

W, H = 512, 256
cx, cy, r = 548.3, 547.3, 540.3  # placerec.data.omni.detect_geometry on fisheye_fau.jpg
lon = (np.arange(W) + 0.5) / W * 2 * np.pi - np.pi
lat = np.pi / 2 - (np.arange(H) + 0.5) / H * np.pi  # +90 at the top row
lon, lat = np.meshgrid(lon, lat)
theta = np.pi / 2 + lat  # angle from the nadir, the lens axis
rad = theta / (np.pi / 2) * r
mx = (cx + rad * np.cos(lon)).astype(np.float32)
my = (cy + rad * np.sin(lon)).astype(np.float32)
pano = cv2.remap(src, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
pano[lat > 0] = 128
cv2.imwrite("equirect_fau.jpg", pano, [cv2.IMWRITE_JPEG_QUALITY, 90])
