"""The synthetic generator's choices that its command line shows (without importing torch):
the test split's share, the default objects, the view modes."""

TEST_FRACTION = 0.2
# Objects whose decomposition is quick (convex, or CoACD in about a second) and that a hand can hold.
DEFAULT_OBJECTS = ["002_master_chef_can", "004_sugar_box", "005_tomato_soup_can", "006_mustard_bottle",
                   "007_tuna_fish_can", "008_pudding_box", "010_potted_meat_can", "011_banana",
                   "040_large_marker", "061_foam_brick"]
VIEWS = ("any", "upright")
