"""WoodPickaxe: wood, a table, a wood pickaxe on Crafter (TreeChop's worlds and splits)."""
