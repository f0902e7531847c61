"""English words that fuzzy correction must leave alone: real words close to the command vocabulary.

`fluorotwin.command.text.tokens` corrects a misspelled word to the closest command or anatomy word
(difflib ratio >= 0.8). A real English word close to one is no misspelling: "present" is not "reset",
"figure" is not "fire", "explore" is not "exposure", "bright" is not "right". `NEAR_VOCABULARY` lists
every word of the CMU pronouncing dictionary (the one `pocketsphinx` ships, ``cmudict-en-us.dict``;
letters only, 5 or more) that such a correction would change; those words are kept as said.

It depends on the vocabulary: `near_vocabulary` recomputes it from a dictionary file, and a test
(skipped without pocketsphinx; every 20th dictionary word) checks that the list below is complete for
the current vocabulary.
Regenerate with ``python -m fluorotwin.command._lexicon > words.txt`` and paste.
"""

from __future__ import annotations

import difflib
import re
import sys
from collections.abc import Iterable
from pathlib import Path


def near_vocabulary(dictionary: str | Path, vocabulary: Iterable[str]) -> frozenset[str]:
    """Words of a CMU-format pronouncing dictionary that difflib (ratio >= 0.8) would correct.

    Parameters
    ----------
    dictionary : path
        One entry a line, the word first (``word(2)`` marks an alternate pronunciation).
    vocabulary : iterable of str
        The words corrections go toward.

    Returns
    -------
    frozenset of str
        The dictionary's words of 5 or more ASCII letters, not in `vocabulary`, with a close match in it.
    """
    targets = tuple(sorted(set(vocabulary)))
    words: set[str] = set()
    with open(dictionary, encoding="utf-8") as lines:
        for line in lines:
            word = re.sub(r"\(\d+\)$", "", line.split(" ", 1)[0]).lower()
            if len(word) >= 5 and word.isascii() and word.isalpha() and word not in targets:
                words.add(word)
    return frozenset(w for w in words if difflib.get_close_matches(w, targets, n=1, cutoff=0.8))


#: Real English words a correction toward the command or anatomy vocabulary would change.
NEAR_VOCABULARY = frozenset("""
aback abbot abele abert abhor ablate abled abler ables aboriginal aborn aborted aborts abott about abreast
acclimation accord achord acord acosta acquired acquirer acquirers acquires actava actuarial adder adena
adjust adora adrea adrenalin adrenaline aerial aeriens afield afire afoot afterall against agana agans agile
aging agins agler agora ahart ahead ainge aisle alain alaine aland alcorta alerts aleve algarin aliens aline
alines alison alive allens allocate allocated allocates allsop alonso alpine alright alsop alston alwine
amaker ambers amble amcore amore amorita ancel ancell ancrum andal andreana andreas anfal angel angeles
angelle anger angie angled anglen angler anglers angles angley anglo anhalt anise ankle annal anora antal
anthis antle antril antrim apostate append appendages appended appoint aquirre arata arbor arched archer
arches archey archie archly arena areta argall arial arise arline arnal arocha arocho arora arrives arrow
arrows arsenal arsenals arter arterial artillery artley artra ashame aside asides aspin aspinall aspinwall
astral aswin athena athene athens atria atriums auble auditor auditors aulana aurich autery autoradiograph
avena aviles avmark await awaits axline baack baade babin bacik backbones backe backed backer backes backhoe
backs backup backus bacterial bacterium badders baden bader badge bagan bahrain baine bains baise balin
ballade banal banes bange bangle bangles banick barach barack baran barbone barch barest bargain barging
barich baring barings barium barking barring barrow barsch barta barter baruch basal basement basements basin
bastone batteries bearing beast beaston beasts behalf behead behring being belittle belittled belittles benes
benter beran bering berling berning beset beside betake bevel bicoastal biddle bight bilateral bines binga
binge bingo bittle black blacks bladders bladed bladen blades blagden blain blaine blake blame blanck bland
blander blane blare blaring blasdel blase blaydes blaze blends blobs blondes bloodiest blose blowdries blowe
blower blowers blowier bluing boart boback boddie bodes bodice bodices bodie bodied bodine bodwell boehl boers
boese bohne boies bolander boles boline bolon bonde bonds boned boner bonet boney bongers bonito bonkers bonne
bonnes bonte bonus bonuses bonwell boone boons bordes borel bores borin boring borne borns borst borth bortz
boswell boulder bounces boveri boward bowed bowell bowels bowen bower bowes bowie bowls bowne bowring bowse
boxes boxwell boyack boyes boyne bracing brack brackin brahmin braid brained brainer brains brainy braise
braised braking brand brani branin brank brann brant branz brase brattin braun braving brawn breads breakfast
breaks brean breasted breastfed breasting breasts breath breeze brest brewing brian bribes bribing brien
bright brighten brine bringle brings brining brink brinn brion briones britain brodie broin broking brolly
bronc bronchial bronchitis brons bronzes browe bruin bruning brunk bruting bryan burack buran burling burning
burping burying byfield bygones byline bynes cabal cable cabot cabral cagan cagle camber cameras cammon
campers canace canale canales canals canam canan canas canceled canceling cancelled cancels cancer canelo
cannibal canova cantel canter canvas capone capsule captivity capua capulet carava carbone cargal carnal
carneal carnival carone carpenter carriage carriages carries carrow carta carter carters carthage cartridges
casal casts casual catone caudle causal cavaco cavan caveat caviar cavitt celine censer centel centenary
centered centering centerior centerre centers centex centner centre centro cerebral cerone cetera chalet
chalmers chamber chambered chambless chana chance chand chanda chanel chantal chard charmer charmers chart
chasers chavers cheat chert chimps chipps chips chirps chloe choon chord chords chose chrome chronar chryst
cibula cirone ciudad clamber clarice cleans cleats cleft clerical cleve climate climates cline clines clive
cliver cloer cloey clogs cloke clone cloned clones clore closed closely closer closes closest closet closets
closeup closs closser closure clots cloud clouse clouser clove clover clower clowers clown clung coalition
coalson coastal codner coenen cofield cognex coined coiner colan colao colborn colds colen coleson colin
coline collate collateral collegiate collie collision collocation colodny cologne colonel colonia colonna
colonus colony color colson colston colton colver commenter commision commoner commoners commonly commons
commotion communion composition compositions conal conard concavity concurrent conde conder condie condry
conely conery cones coney confer conger conkel conkey conkle conlee conley conlon conned conner connie conrad
conrey conroe conser constable conte contel contos convex convey conyer coonce coone cooner coones cooney
coons coover copen coplen coptic corbit corbitt corda corday corded corder cordes cordie cordis cordle cordon
cordry cords cordts cordy corne cornea cornel corner cornet corney cornie cornstalk corollary corona coronal
coroner corrente correnti corse corso cosey cosme cosner costa costabile costales costar costas coste costly
costra costs cotner cotney coull coulon coulson counce coupled couse cover covers covert covertly coward
cowards cower coxon coyne coyner cozine crail crain crance crandall cranfill crase crest cribbs cribs crise
croll cronce crone cronen croner croney croon cropp crops crose crosstalk croup crowne crunk culinary curren
currence currency currens currently currents cutaneous cystic dagan dagle daise damore dangle dangled dangler
dangles darrow darter dault dealt decrees deface defaulted defaulter defaulters defaulting defaults defrees
defreese degrades degree degreed deiss deline deliver demark demore demur demurs denault deneault deorbit
deposition depositional depositions devault diddle diffusion dinoto disch disco discos discus discuss disks
dislocate disown displace displayed displaying displays displease disposition dispositions diver dominus
donato dones doolittle dorta dostal dover dowden dowel dowen dower dowlen downe downed downen downer downes
downey downie downs downum downy drain drees dribs dring droll drover drown drowns drunk dufault duper eagan
eagle earth easement eatable eateries eatery ebright echard edmark efface egeland egland eight eighteen ekins
elaine eland elects eline elmore elvis embark embodies emerge emergence emergencies emergent enasa enclose
enfield england englands engle enright enrile enroll enter enters entice entler epicenter epicure epicures
erase erhard erline erven esmark espinal esses estrich eternal ethene ether ethics evens evins ewart ewing
exline explore expose exposed exposes exposition expositions exposures fable facade faced facer faces facet
facets facey fachet facie facile fagan fagin faire fairer faires fairey faivre fangle fangled farace farce
farrow faucet faull fault faunce feild fekete felda felde feldt feline fenter ferret feuer fewest fiance fibre
fibres fiddle fidel fielded fielden fielder fields fiend fiends fierce fifield figel fight figure filed filets
finder finds fined finton fiore firearm firearms fired fires firfer firmed firmer fixed fjeld fleet fleets
fleur flied flier flighty flook florio floro flowe flower flowers flowery flung fluor fobes focused focuses
foliation fones foote footed footer forearms forebear forewarn forgot forswear forwards fouls fours fouse
foust fouts frace frain fraire fraiser france frase frear freese freest freet freezer freezers freezes freight
freind freire frese fried friel friend frieze fright frighten fulfil fullam fullen fuller fully fusion gable
gabor gagan gagarin gains galan galin galla galland gallas galle gallen galler galles gallet galley galli
gallia gallic gallik gallo gallon gallop gallos gallow galls gallup gallus ganda gandy gange gangl garin
garland garrow garter garters gaulle gavin gelfand genter ghandi gidney gilland girven given givens giver
givers gives giveth givler gladd glade glades gladis gladu gladys glahn glanced glander glandon glanz glean
gleaned glens glide glines globe globes globex globs glover glower glues gluts godown golan goland golightly
gornto gould gover govern govier goward gower gradus grain grall grand grands greet grieve gring grise groll
grover guinto hable hagan hagin hagle haigh hairdo haired halifa halite hallet halted halter haltom halton
halts hamberg hambros hamlet hammers hampers handa handed handel hander handke handle handly hands handy
haneda hanged hanold harada harald hardee harden harder hardey hardie hardin hardly hards hardt hardy harlot
harmed harned harold harped harries harrod harrow harsch harte harter harth hartl hartlage harts hartt harty
hartz hatred havard hazard headed headen header heads heady heald healed health heaped heard hearl hearn hears
hearst hearted hearten hearth hearths hearts hearty heated heath heats heaved hebard heckart hegarty hegland
heighten heins helens henard herald herdt herne herre herst herta hertz herve heward highflier highlands
highlighted highlighting highlights highs hight hightower hignight hiland hilger hinger hinton hippos hipps
hither hittle hoard hoards hoback hocus hogland holder holders holme holmen holmer holmes homage hombre homed
homely homen homer homers homeruns homes homey homme hommel hommes homsey hones hoots hoover horacia horacio
hormel horta hotard hotline hotlines hover hoverfly hovers howard hower howmet huard humber humerous humes
hummer humor humorous humus huppert hyland ibiza identifying identity idoney iliad imagery images imagine
implanted implanting implants imposition indeed indemnify inderal indus inferiority infernal inferno infield
ingle inheritor initio inlets inline inside intake integra integral integrals interior interiors interminable
interminably intermolecular intern internalize internalized internally internatonal interns interval intervals
intone intro intron intros invertebrate invertebrates isleen islets isomer istat ivens ivern ivers ivery ivins
jacquie jangle jangled jobes joint jones joust julina juline juppe jurist justa justen juster justin justis
justly justo justus justy kable kagan kagin karach karch karter kasal khalaf kiddle kight kindness kines
kinley kinney kinsey kinton kinzey kittle kleine kleve klier kline klinge klinke klose kneed knighten kobes
kontos koppen korver kostal kover krain kribs kring krise kroll krull kulla kully kuper kupper kuwait labine
labor lacava lacteals ladder ladders laden lader ladle ladue lagan lagle laine lamine lamore landa lande
landes landi landis lando lands landt landy lange langley lanthier lapine lapoint laporta larch larche larine
larrow latella later laterally laterites laterza laudatory laude laver lavine leans learns lease leased leaser
leases leave leavell lebel lefort lefton lefty leier leighty leinen leiner leins lemans lemons lemur lemurs
lends lenis lenius lenos lenses lents leoine leones lepine letsch letson letts leung leval levee leveled
levell levels leven levens lever levey levie levine levins lewins lexine liane lianne liddle liden liener
liens lifer light lighten lightens lightle lightly lighty likens lilac lilia limine limned linage lince linde
linden linder lineal linear lined linen linens liner liners lines lineup linger lingle lings linke linked
linker linley linne linnea linnet linney linse linsey lintel linton linus linzer linzey lionel liter literal
litle litten litter litteral littleboy littler littles littlest littleton lived liven livers livery lives
livor loathe lobbed lobbies lobed lobel lobell lober loberg lobos lobue lobules locale located locatelli
locates locus loder lodes loeber loehr loera loess loewe loews loges lohse loise loker loner lones longs
looked looker lookit looks lookup loose loper lopes lorber losec losee loser loses losey lounge lounges louse
lover lovern lovers loves lovler lowder lowen lowered lowers lowery lowes lowey lowry lowther loyer lubar
lukens lumbard lumber lumbra luminary lunge lunged lunger lunges luong luongo luper lupine luring lutes luvena
lykens lysine lyttle mable macke mackel macken mackey mackie madge madore maersk magan magee magel mager mages
magie magin mahnke maims mains makela maker makers makes makeup maline malle mallo malls mally malsom malson
maluso mandibular mange mangle mangled mangles manke manker mankey manske manus marak march marche marchi
marcks marek marge marich marik markan marke marked markee markel marken marker market markey markie markin
markka markle marko markos markov markow marks markum markup markus marky marries marrow marsal marsch marta
martek martella marter maske masked masker material materials materiels maternal mathis mattke matzke maull
maxim maxims maximum maxis maxus mcavity mccommon mccommons mccone mccord mchone mckone mcquire mcright meaker
meddle medics medicus meditrust medium mediums medusa meline melius melodious menter menus mergen metacarpals
middleman middlemen middlesex middleton midler might mikus minas minds mineral mines mings mingus minibus
minimum minimums minis minks minns minsk minto minton mints minuscule minuses minutes misidentify miyake
mlotok moerbe moerke mofield mojave moline mones monroe monus moore moored moorer moores morace morale morden
morea moreau moree moreen morel morell moren morena moreno morera mores moreso moret moretz morey morgen
morgue morice morine morken morley morose morren morrie morse morsel mortal mortem morten morter mortie morven
morze motive mould moulder moulinex mourer moved mover movers moves movie movies mower mowrer mowrey muckle
muddle mules muscled muses musicals mutable mutschler myhand myocardial nadal naeve nagai nagin nagle
nancarrow nangle naral narron narrowed narrower narrowest narrowing narrowly narrows nasally nasca nasta natal
native natives naval neared neave necked nedved needed needle needs needy neeld negate negated negates
negatively negatives nerves nervy nested netted neural neuronal neutralism neutralist neutrality neutralize
neutrally neutrals nevel never neves neveu newgate newill nield night nightly niver nobodies nogle
nonemergency norther northern nosal notable nother nowhere numerous nvhome obese obeys obits oblander ocana
offield ohaver ohland okayed okays okray oland oldies olinde olive oliver olivera oliveri olivero olivier
olson olver olvera ominous online ontko onward onwards opened opener openly opens operan opine oppens opper
opposition oppositions optica optical optics orbin orbis orbital orbited orbiter orbits ordinary orear orfield
origin originality originally originals originate origins oritz orson ospina other ourso outlier outliers
outlined outlines outlive outlived outlives outlying outshine outwards ovens overbay overby overdo
overexposure overfly overlaid overlain overland overlap overlaps overlays overley overload overly overpay
overplay overplayed overplays overs overstay overt overtly overy owing owner pacella pagan paine paint palace
palatable palates palatine palese palla pallante palmateer palmatier palpitate pamella panacea panella pangle
panther panthers paolella paper paranoid parch parekh parella parental parikh parka parkas parke parked parker
parkes parkey parkin parks parnella parodied parrella parrow parsky partch parti partida partido partied
parties patchell patel paternal paulus pearse peart pease peasey pedicure peine pella peluso peper perfusion
perlis petrella phalange pharynx phipps picone pictured pictures picturetel piddle pilate pineal pined pineo
piner pines pinot pinta pinto pints piper pitre pittle piver planes plant plante plasse plate plated platek
platen plater plates platte pleads pleas pleased pleaser pleases pleasure pleasures pleats plese plexus plier
plover plucks plugs plumes plums plunge plunges plural plurals pluses plush poarch pocus poinot pointe pointed
pointer points pointy polaroid polin pollination polston polus ponte ponti ponto ponton ponts popken poppen
porta portable portables portales portals portia portion portly portrayal portugal posit positioned
positioning positions positron positrons postage postal postdate postdated postdates posting postino poston
postulate posture potable potala potatoe potion potions power praise praised praises prances present preset
press prest prima primacy primarily primark princess prine pring print probate procardia proceeds proceso
processed processes processing procession processor processors produces profess progress pronto proposition
propositions prorate proscription pross prostatic prostitution prostrate protests prowess puncture pyper
quarterly quick quickel quinto quire rabin radin radiographic radiography radios radish radium ragain ragan
ragin ragland ragle raids raile rails raina raine rains rainy raisa raised raiser raisers raises raisler
ranchera range rania raptorial raser rasey raske ravin reacquire reacquired readus realise rearm rease reback
recast record recurrent redeposition rediffusion redisplay reemergence reese reetz refocus regents regiment
regiments reimposition reins reise reisert reist relocate relocated remake remark remote removable removed
remover removes renal renter reopen reposition repositioned reprocess resent resents reser resetar resets
reshot reside reske respect restart restate resto restraint restricted restricting restriction restrictions
restrictive restricts rests retake retract reuse reust revel review rhome ribas riddle riese righi righted
righter rightly righto rights righty ringe ringo rings rinse risen riser rises riske risse rittle river roback
robes rodell roell roelle roese roever rolla rolle rolled rollei rollen roller rollet rolley rolli rollie
rollin rollo rolls rolly rolon roseate rosell rosette rotated rotates rotted rotten rotter routine routines
rover rovers rovner rowell rower royall rozell ruback ruest rumor rumore runck rungs runko ruppe ruppert
ryback sable sacra safire sagan saine saline salle salls sally salmen salome sambre sameer samek sames samet
sammet sammie samper sampey sample sampre samsel samuel santella sarcophagus sarich sarti sartorial sarum
satirical sawin sawing scala scandal scapa scarpa scarpulla schaber schabes schamber schmall scholer schone
schoo schott schow schrum schulder schuler schwing scinto scold sconce scone scones scoot scored scrawl scroll
scull scupper seamen search sebring second secondaries secondarily secondly secord sediment sediments segall
segmented segmenting seide seidel seiden seider seine selie semen semmens senter sergeant sergeants sergent
serum serve sesame sewing shadow shaft shall shalt shame shamed shamel shames shand shands shandy shard shards
shared sharum shead shear sheard shere shiff shiflet shifted shifter shifts shifty shine shing shinto shipes
shipps ships shirt shits shohat shoko sholto shomo shontz shoob shook shoop shooter shoots short shorts shortt
shorty shortz shots shott shotts should shouldered shouldering shoulders shout shouts shover showa showed
shower showing shown shows showy shrift shrout shudder shuldiner shuler shull shumer siang sidden siddle sided
sidek sidell sider siders sides sidey sidle sidled sidler sidles sidley sidney siemens sifts sight signal
since siner sines singe singh sings sinton sinus sitar siver skewing skill skulk skulls slade slaine sleight
sleven slice slider slides slife slight slights slime sliney sling sliver slivers sloate slobs slover slower
slowing slugs slung smail smale smallen smaller smalley smalls smart smeal smell smolder smoot smull snape
snapp snappy snaps sneed snide snider snitch snover snowing soffit soften softer softly sohmer solder soldier
soldner solid solie solon solver somber somer somers somes somesh somme sommer sones soots sooty souder
souders soulier sounder soward sowards sower sowing spain spall spangle spark sparks sparky spease spewing
spice spidel spider spidle spied spiel spier spies spigner spike spilde spina spinale spindel spindle spines
spink spinner spinney spino spins spiny spiral spire spite splaine splendid spomer sposito spreen sprightly
sramek staar staat stabile stable stabler stables stabley stach stadt stahr stair stake staked staker stakes
stale stall stamer stamey stangle stanke stant starch stare stark starke starlet starlight starlit starn starr
stars starsight started starter startle starts startup stary state stats statz stear stelmach stern sternem
steuart stewards stewart stewing stilt stilts stine sting stitch stolp stolpe stoma stomachs stomp stoop
stoops stopa stopka stops stouder stoup stover stowing strachan straightaway straightedge straightened
straightening straightens straighter straights strait straits strangulate straughter streight strict stride
stroll strome stronach stroop strope stroup strube strum strunk strut struve stuart stuarts stull stunk
stylized suing sulfide sullo sully sumrall super superiority superiors supervisor supervisors supervisory
supine supper suppers supposition suppositions swain swart swatch swaying sweig swider swiech swift swill
swine swinger swingle swings swink swint swiping switched switcher switchers switches switching swung taber
tableau tabled tabler tables tablet tablets tabor tacke tacked tacker tackle tagle taher taibi takeda takei
taken takeo taker takers takes taketa taketh tales talked talker talkie tamke tange tangle tangled tangles
tanke tanked tanker tarot tarte tarter tarts tartt tartu tasked tasker taube tauke taxable teale teare tenable
terex terre terse thaden thais thatch theano theatre thede theel thein their theirs theis theism theiss thelen
thelin theme thence theon theone theorem thera therat thereby therein thereof thereon theresa therese thereto
therien therm thermae theron these thesis thetis theurer thien thier thies thighs thing things thinks thins
thirds thirst thoen thoene tholen thome thomes thoren thoro thorson thread threat three threw thrips throat
thrun thunk thwart tiberia tighe tight tightened tightening tightens tighter tightest tightly tilted tilth
tilton tilts timor tincture tinto tinton tittle toads toback tobia toilet toliver tones tonto tonton topic
torno torok torque torsion torsos torts tosco tosto touro tours towel tower trabue trace tracheal trachsel
train traipse tramble tranche tranches transact transacted translated translates translating translation
translator translators transplant transplanted transplants treadstone trest trial trials tribal tribes
trilateral trnka troll trolls troupe trubey truce truck trude trudel trudge trudie truell truer truest truett
truex trunks tudor tumors tunable tunks tunku tupper tutor twardy twill twitch uhland uland uncommon unicenter
unilateral unjust unnerve unrestricted unroll unsightly untoward untrue upped uppers upright upshot upside
upstart upstate upswing uptake using uther valens vedis veils venal venard venema venice venita venter ventre
ventricles ventricular vents venus verbal verdin verena verina verine verla vermin verna vernal verona
vertebrate vertebrates vertel vertibrak verve vesel vesna vessel vessell veteran vetere vexing vezina vienna
viens viewed viewer views vines vinso vinton visual visualized visualizing vittle vowel vrain wagle waide
waist waists waite waited waiter waites waits waitt walnut wanat wangle wangled wangler wanta wante wanted
wanton wants wantz wapiti wards watery wathen weant webre weide weidel weider weill weins weith werke werle
werne werre wessells wessels weyant wheat wheel whereas whereby wherein wherley whipps whips whore wiant
widder widdle widell widely widen widens wider widest widger widget widmer widner width widths wiedel wieden
wieder wield wight wilde wilden wilder wildes wildey wildly willa willam wille willed willem willen willer
willes willet willey willi willie willig willis willke willms willow wills willse willy wiltel winant winded
winder windes windle winge wingo wings wintom winton wirth witch witchy witham withe withee withem wither
withey within woldt world wound wrangle wrest wright wrights wring writhe wyant wygant wymore yarrow yield
zeroed zeroes zeroli zeros zervos zones zoomed zooms
""".split())


if __name__ == "__main__":
    from pocketsphinx import get_model_path

    from .text import correctable_words

    found = near_vocabulary(Path(get_model_path()) / "en-us" / "cmudict-en-us.dict", correctable_words())
    sys.stdout.write("\n".join(sorted(found)) + "\n")
